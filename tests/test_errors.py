"""Every bad request gets the right status and a message naming the field, changes nothing,
and the server (and the other pools) carry on."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

import hcg
from hcg.client.tensor import encode
from hcg.v1 import sim_pb2 as pb

INVALID = grpc.StatusCode.INVALID_ARGUMENT


@pytest.fixture
def pool(client):
    created = client.create_pool(2, seed=21, max_obstacles=2)
    client.reset(created.pool_id)
    yield created.pool_id
    client.close_pool(created.pool_id)


def raw_step(client, pool_id, actions: pb.Tensor, grasp: pb.Tensor | None = None):
    req = pb.StepRequest(pool_id=pool_id, actions=actions)
    if grasp is not None:
        req.grasp.CopyFrom(grasp)
    try:
        client.stub.Step(req, timeout=30)
    except grpc.RpcError as e:
        return e.code(), e.details()
    pytest.fail("the bad step was accepted")


def assert_untouched_and_serving(client, pool_id, step_before: int):
    """The refused request moved nothing: the next good step is step_before + 1."""
    batch = client.step(pool_id, np.zeros((2, 6), np.float32))
    assert batch.info["step"].tolist() == [step_before + 1] * 2


@pytest.mark.parametrize(
    "tensor, words",
    [
        (encode(np.zeros((2, 5)), np.float32), ["actions", "shape", "[2, 6]"]),
        (encode(np.zeros((3, 6)), np.float32), ["actions", "[2, 6]"]),
        (encode(np.zeros((2, 6)), np.float64), ["actions", "DTYPE_FLOAT32"]),
        (pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[2, 6], data=b"\0" * 40), ["actions", "48 bytes"]),
        (pb.Tensor(), ["actions"]),
    ],
)
def test_malformed_actions_are_invalid_argument(client, pool, tensor, words):
    code, message = raw_step(client, pool, tensor)
    assert code == INVALID
    for w in words:
        assert w in message, message
    assert_untouched_and_serving(client, pool, 0)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("transport", ["unary", "stream"])
def test_non_finite_actions_name_env_and_index(client, pool, bad, transport):
    a = np.zeros((2, 6), np.float32)
    a[1, 4] = bad
    with pytest.raises(hcg.HcgError) as e:
        if transport == "unary":
            client.step(pool, a)
        else:
            stream = client.stream()
            try:
                stream.step(pool, a)
            finally:
                stream.close()
    assert e.value.code == INVALID
    assert "env 1" in e.value.message and "action[4]" in e.value.message
    # The google.rpc.BadRequest detail names the request field, over the stream as well.
    assert e.value.field == "actions"
    assert e.value.field_violations == (("actions", e.value.message),)
    assert_untouched_and_serving(client, pool, 0)


def test_bad_grasp_tensor(client, pool):
    grasp = pb.Tensor(dtype=pb.DTYPE_BOOL, shape=[2], data=b"\x01\x07")
    code, message = raw_step(client, pool, encode(np.zeros((2, 6)), np.float32), grasp)
    assert code == INVALID and "grasp[1]" in message
    assert_untouched_and_serving(client, pool, 0)


def test_unknown_pool_is_not_found(client):
    for call in (
        lambda: client.step("pool-0-nope", np.zeros((1, 6), np.float32)),
        lambda: client.reset("pool-0-nope"),
        lambda: client.render("pool-0-nope"),
        lambda: client.close_pool("pool-0-nope"),
    ):
        with pytest.raises(hcg.HcgError) as e:
            call()
        assert e.value.code == grpc.StatusCode.NOT_FOUND and "pool-0-nope" in e.value.message
        # Only INVALID_ARGUMENT carries a BadRequest.
        assert e.value.field is None and e.value.field_violations == ()


def test_unknown_env_ids_and_seed_counts(client, pool):
    with pytest.raises(hcg.HcgError) as e:
        client.reset(pool, env_ids=[0, 5])
    assert e.value.code == INVALID and "env id 5" in e.value.message
    assert e.value.field == "env_ids"
    with pytest.raises(hcg.HcgError) as e:
        client.render(pool, env_ids=[2])
    assert e.value.code == INVALID and "env_ids" in e.value.message
    assert e.value.field == "env_ids"
    with pytest.raises(hcg.HcgError) as e:
        client.reset(pool, env_ids=[1], seeds=[1, 2])
    assert e.value.code == INVALID and "seeds" in e.value.message
    assert e.value.field == "seeds"
    assert_untouched_and_serving(client, pool, 0)


@pytest.mark.parametrize(
    "options, field",
    [
        ({"max_obstacles": 12}, "max_obstacles"),
        ({"min_obstacles": 5, "max_obstacles": 3}, "min_obstacles"),
        ({"num_points": 0}, "num_points"),
        ({"num_points": 256, "max_target_points": 300}, "max_target_points"),
        ({"horizon": 0}, "horizon"),
        ({"image_size": 4}, "image_size"),
        # Only procedural objects have a validation split (protocol 2.0's held-out objects).
        ({"object_set": "household", "split": "validation"}, "split"),
    ],
)
def test_options_out_of_range(client, options, field):
    before = client.info().pools_open
    with pytest.raises(hcg.HcgError) as e:
        client.create_pool(2, **options)
    assert e.value.code == INVALID and f"options.{field}" in e.value.message
    assert e.value.field == f"options.{field}"
    # The refused pool was never made; a good one still is, and counts.
    assert client.info().pools_open == before
    created = client.create_pool(1, max_obstacles=1)
    try:
        assert client.info().pools_open == before + 1
    finally:
        client.close_pool(created.pool_id)
    assert client.info().pools_open == before


def test_the_validation_and_fit_splits_make_scenes_and_echo(client):
    # Protocol 2.0's splits of the procedural train objects: pools on them play scenes.
    for split in ("validation", "fit"):
        created = client.create_pool(1, seed=5, split=split, max_obstacles=1)
        try:
            assert hcg.client.connection.options_dict(created.options)["split"] == split
            client.reset(created.pool_id)
        finally:
            client.close_pool(created.pool_id)


def test_zero_envs_and_unknown_enum_values(client):
    with pytest.raises(hcg.HcgError) as e:
        client.create_pool(0)
    assert e.value.code == INVALID and "num_envs" in e.value.message
    assert e.value.field == "num_envs"
    req = pb.CreatePoolRequest(num_envs=1, options=pb.PoolOptions(object_set=42))
    with pytest.raises(grpc.RpcError) as e:
        client.stub.CreatePool(req, timeout=30)
    assert e.value.code() == INVALID and "object_set" in e.value.details()
    # Read straight off the trailer, as any gRPC client would.
    assert hcg.client.errors.field_violations(e.value)[0][0] == "options.object_set"


def test_client_side_option_checks():
    with pytest.raises(TypeError, match="unknown pool option"):
        hcg.client.connection.pool_options(max_obstacle=3)
    with pytest.raises(ValueError, match="split"):
        hcg.client.connection.pool_options(split="holdout")


def test_stepping_a_finished_episode_without_auto_reset(client):
    created = client.create_pool(1, seed=3, max_obstacles=1, auto_reset=False, horizon=1)
    try:
        with pytest.raises(hcg.HcgError) as e:
            client.render(created.pool_id)
        assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION and "Reset" in e.value.message
        with pytest.raises(hcg.HcgError) as e:
            client.step(created.pool_id, np.zeros((1, 6), np.float32))
        assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION
        client.reset(created.pool_id)
        batch = client.step(created.pool_id, np.zeros((1, 6), np.float32))
        assert batch.info["done"].all() and batch.info["termination_name"][0] == "timeout"
        with pytest.raises(hcg.HcgError) as e:
            client.step(created.pool_id, np.zeros((1, 6), np.float32))
        assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION and "reset" in e.value.message
    finally:
        client.close_pool(created.pool_id)


def test_limits_are_resource_exhausted_and_freed_on_close(start_server):
    server = start_server("--max-envs-per-pool", "3", "--max-envs-total", "4")
    with hcg.Client(server.address) as client:
        with pytest.raises(hcg.HcgError) as e:
            client.create_pool(4)
        assert e.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED and "per pool" in e.value.message
        first = client.create_pool(3)
        with pytest.raises(hcg.HcgError) as e:
            client.create_pool(2)
        assert (
            e.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED and "limit of 4" in e.value.message
        )
        assert client.info().envs_in_use == 3
        client.close_pool(first.pool_id)
        second = client.create_pool(2)
        assert client.info().envs_in_use == 2
        client.close_pool(second.pool_id)
    assert server.alive()


def test_unknown_or_repeated_step_images(client):
    with pytest.raises(ValueError, match="images"):
        client.create_pool(1, images=("thermal",))
    for images in ([9], [pb.IMAGE_KIND_DEPTH, pb.IMAGE_KIND_DEPTH]):
        req = pb.CreatePoolRequest(num_envs=1, options=pb.PoolOptions(images=images))
        with pytest.raises(grpc.RpcError) as e:
            client.stub.CreatePool(req, timeout=30)
        assert e.value.code() == INVALID and "options.images" in e.value.details()
