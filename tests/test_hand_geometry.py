"""The Panda hand's geometry the server reports (`GetServerInfo`'s `hand`, `Client.hand()`):
the numbers `hcg_core::hand` documents, the ones the loss's control points share with it, and
the grasp centre the server's expert really grasps with. `DOCUMENTED_HAND` is those documented
numbers, for the tests that draw or imagine without a server (test_plots, test_evaluate,
test_train_parts); the first test here pins it to the server's."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from hcg.client import HandGeometry
from hcg.models.losses import PANDA_GRIPPER_POINTS_M

# server/core/src/hand.rs, as its doc comments give them.
DOCUMENTED_HAND = HandGeometry(
    tcp_in_hand_m=(0.0, 0.0, 0.1034),
    finger_open_m=0.04,
    finger_root_z_m=0.0584,
    finger_tip_z_m=0.113,
    finger_half_extents_m=(0.0105, 0.015, 0.0273),
    palm_half_extents_m=(0.03, 0.105, 0.03),
    palm_centre_z_m=0.03,
    camera_in_hand_m=(0.065, 0.0, 0.04),
    camera_tilt_deg=15.0,
)


def test_the_server_reports_the_documented_hand(client):
    hand = client.hand()
    assert isinstance(hand, HandGeometry)
    assert client.hand() is hand  # asked once per client
    for f in dataclasses.fields(HandGeometry):
        assert getattr(hand, f.name) == pytest.approx(getattr(DOCUMENTED_HAND, f.name)), f.name
    with pytest.raises(dataclasses.FrozenInstanceError):
        hand.finger_open_m = 0.05  # type: ignore[misc]


def test_the_hand_is_finite_and_in_sane_ranges(client):
    hand = client.hand()
    for f in dataclasses.fields(HandGeometry):
        value = getattr(hand, f.name)
        values = value if isinstance(value, tuple) else (value,)
        assert all(math.isfinite(v) for v in values), f.name
        if f.name.endswith("_m"):
            assert all(abs(v) < 0.3 for v in values), f"{f.name} = {value}: not a hand's size"
    for name in ("tcp_in_hand_m", "finger_half_extents_m", "palm_half_extents_m"):
        assert len(getattr(hand, name)) == 3
    assert all(v > 0 for v in hand.finger_half_extents_m + hand.palm_half_extents_m)
    # The TCP on the hand's z axis, between the finger roots and the tips.
    x, y, z = hand.tcp_in_hand_m
    assert x == 0.0 and y == 0.0
    assert 0.0 < hand.finger_root_z_m < z < hand.finger_tip_z_m
    assert hand.finger_tip_z_m == pytest.approx(
        hand.finger_root_z_m + 2 * hand.finger_half_extents_m[2]
    )
    assert 0.01 < hand.finger_open_m < 0.1  # the Panda opens 8 cm in all
    assert 0.0 < hand.camera_tilt_deg < 90.0
    # HandGeometry refuses what no hand can be.
    with pytest.raises(ValueError, match="finite"):
        dataclasses.replace(hand, finger_open_m=float("nan"))


def test_the_loss_points_share_the_hands_opening_and_finger_roots(client):
    # The loss's control points are its own definition (the paper's gripper points: origin,
    # finger roots, two pairs along the fingers); the opening and the roots are the hand's.
    hand = client.hand()
    points = np.array(PANDA_GRIPPER_POINTS_M)
    assert tuple(points[0]) == (0.0, 0.0, 0.0)
    assert np.all(points[:, 0] == 0.0)
    np.testing.assert_array_equal(np.abs(points[1:, 1]), hand.finger_open_m)
    roots = points[1:3]
    np.testing.assert_array_equal(roots[:, 2], hand.finger_root_z_m)
    np.testing.assert_array_equal(np.sort(roots[:, 1]), [-hand.finger_open_m, hand.finger_open_m])


def test_the_expert_grasps_the_target_at_the_reported_tcp(client):
    """The server's expert puts its grasp centre (between the contacts, inside the object) at
    the TCP it reports: in each chosen grasp's hand frame the reported TCP's z lies within the
    target cloud's extent along the approach axis, on every scene, while a TCP 3 cm nearer the
    palm or the tips would leave some scene's target."""
    tcp = client.hand().tcp_homogeneous()
    pool = client.create_pool(4, seed=0, auto_reset=False)
    extents = []
    try:
        for start in (0, 4, 8):
            batch = client.reset(pool.pool_id, seeds=list(range(start, start + 4)))
            plans = client.plan(pool.pool_id)
            for i, p in enumerate(plans):
                if not p["found"]:
                    continue
                world_from_ee = batch.info["world_from_ee"][i]
                points = batch.points[i]
                target_ee = points[points[:, 3] < 0.5, :3].astype(np.float64)
                grasp_from_ee = np.linalg.inv(p["world_from_grasp"]) @ world_from_ee
                target = target_ee @ grasp_from_ee[:3, :3].T + grasp_from_ee[:3, 3]
                extents.append((target[:, 2].min(), target[:, 2].max()))
    finally:
        client.close_pool(pool.pool_id)
    assert len(extents) >= 8, f"only {len(extents)} of 12 scenes had a plan"
    z = tcp[2]
    assert all(lo < z < hi for lo, hi in extents), (z, extents)
    for shifted in (z - 0.03, z + 0.03):
        assert not all(lo < shifted < hi for lo, hi in extents), (shifted, extents)


def test_cli_info_prints_the_hand(server):
    out = subprocess.run(
        [sys.executable, "-m", "hcg", "info", server.address],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    lines = {line.split("  ")[1].strip(): line for line in out.stdout.splitlines()[1:]}
    assert "(0, 0, 0.1034) m in the hand frame `ee`" in lines["hand TCP"]
    assert "open to y = +-0.04 m, z 0.0584 m (root) to 0.113 m (tip)" in out.stdout
    assert "tilted 15 deg" in out.stdout
