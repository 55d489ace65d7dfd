"""The low-level client: one gRPC channel to a server, pools, and batched calls that return
numpy arrays. Every failure is raised as ``HcgError``.

Every unary call has a deadline (``DEADLINES_S``, or ``deadline_s`` for all of them), and the
channel pings the server every ``keepalive_s`` seconds, so a server that stops answering (frozen,
stopped, or gone with the network) fails the call, streams included, with an error naming its
address instead of hanging. A server with a token (``hcg-server serve --token-file``) needs
``token=`` (or ``HCG_TOKEN``); one with TLS needs ``tls_root_cert=`` (or
``HCG_TLS_ROOT_CERT``), the PEM certificate that signed the server's.

``step_async`` starts a Step and returns a handle at once (``handle.result()``), to overlap the
simulator with the learner; ``send``/``recv`` step a pool asynchronously in the EnvPool manner
(``batch_size`` envs per ``recv``, set at ``create_pool``). ``save_state``/``restore_state``
branch an episode: an env's whole state as opaque bytes, put back into the same env or one of
another pool with the same options, which then continues bit for bit; ``probe_grasp`` says what
a grasp asked now would end in, tried and undone in the server. ``capabilities``/``require``
say which optional features the server has."""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from hcg.client.errors import HcgError
from hcg.client.hand import HandGeometry
from hcg.client.tensor import decode, encode
from hcg.v1 import sim_pb2 as pb
from hcg.v1 import sim_pb2_grpc as pb_grpc

# Observations of large pools are tens of MB; the server bounds its replies (--max-reply-mb),
# so the client takes whatever it sends.
_CHANNEL_OPTIONS = [
    ("grpc.max_receive_message_length", -1),
    ("grpc.max_send_message_length", 256 << 20),
    # A connection of its own per Client: the server gives a pool to the connection that
    # created it (and frees it when that connection closes), and gRPC would otherwise share one
    # connection among the channels of a process.
    ("grpc.use_local_subchannel_pool", 1),
]

# Seconds each unary call may take, generous for a loaded machine: building or resetting 128
# envs, or planning for them, takes minutes there.
DEADLINES_S = {
    "GetServerInfo": 30.0,
    "ClosePool": 60.0,
    "Step": 120.0,
    "SendStep": 30.0,
    "RecvStep": 120.0,
    "Reset": 300.0,
    "Render": 300.0,
    "CreatePool": 600.0,
    "Plan": 600.0,
    "SaveState": 120.0,
    # A restore into an env on another scene rebuilds that scene first, as a reset does.
    "RestoreState": 300.0,
    # A close and lift per env, as a grasp step's.
    "ProbeGrasp": 120.0,
}
# Seconds between keepalive pings; a ping unanswered for as long again fails the calls in
# flight (the server answers pings even while every simulation thread is busy).
KEEPALIVE_S = 20.0


def _env_float(name: str) -> float | None:
    value = os.environ.get(name)
    return float(value) if value else None


OBJECT_SETS = {"procedural": pb.OBJECT_SET_PROCEDURAL, "household": pb.OBJECT_SET_HOUSEHOLD}
SPLITS = {"train": pb.SPLIT_TRAIN, "test": pb.SPLIT_TEST, "all": pb.SPLIT_ALL}
IMAGE_KINDS = {
    "rgb": pb.IMAGE_KIND_RGB,
    "depth": pb.IMAGE_KIND_DEPTH,
    "labels": pb.IMAGE_KIND_LABELS,
    "overview": pb.IMAGE_KIND_OVERVIEW,
}
IMAGE_NAMES = {v: k for k, v in IMAGE_KINDS.items()}
TERMINATIONS = {
    pb.TERMINATION_UNSPECIFIED: "",
    pb.TERMINATION_SUCCESS: "success",
    pb.TERMINATION_COLLISION: "collision",
    pb.TERMINATION_DROPPED: "dropped",
    pb.TERMINATION_TIMEOUT: "timeout",
    pb.TERMINATION_FAILED_GRASP: "failed_grasp",
    pb.TERMINATION_UNSTABLE: "unstable",
}
_TERMINATION_NAMES = np.array([TERMINATIONS[c] for c in sorted(TERMINATIONS)] + ["?"])

# PoolOptions fields a caller may set, with the Python type each takes.
POOL_OPTIONS = {
    "object_set": str,
    "split": str,
    "min_obstacles": int,
    "max_obstacles": int,
    "num_points": int,
    "max_target_points": int,
    "horizon": int,
    "auto_reset": bool,
    "image_size": int,
    "visual_meshes": bool,
    "images": tuple,
    "grasp_trigger_points": int,
    "grouping": tuple,
}


def grouping_spec(levels: Any) -> pb.GroupingSpec:
    """``PoolOptions.grouping`` from levels, each ``(npoint, radius_m, nsample)`` or an object
    with those attributes (``hcg.models.sizes.SetAbstractionConfig``; for a whole encoder use
    ``hcg.models.sizes.grouping_levels``)."""
    if isinstance(levels, (str, bytes)) or not hasattr(levels, "__iter__"):
        raise ValueError(
            f"grouping must be a sequence of (npoint, radius_m, nsample), got {levels!r}"
        )
    spec = pb.GroupingSpec()
    for level in levels:
        if hasattr(level, "npoint"):
            level = (level.npoint, level.radius_m, level.nsample)
        try:
            npoint, radius_m, nsample = level
        except (TypeError, ValueError):
            raise ValueError(
                f"each grouping level must be (npoint, radius_m, nsample), got {level!r}"
            ) from None
        for name, v in (("npoint", npoint), ("nsample", nsample)):
            if int(v) != v or v < 0:
                raise ValueError(f"grouping {name} must be a non-negative integer, got {v!r}")
        spec.levels.add(npoint=int(npoint), radius_m=float(radius_m), nsample=int(nsample))
    return spec


def _grouping_tuples(spec: pb.GroupingSpec) -> tuple[tuple[int, float, int], ...]:
    """The levels of ``PoolOptions.grouping`` as ``(npoint, radius_m, nsample)`` tuples."""
    return tuple((lv.npoint, lv.radius_m, lv.nsample) for lv in spec.levels)


def pool_options(**options: Any) -> pb.PoolOptions:
    """``PoolOptions`` from keyword arguments; unknown names and bad values raise ValueError."""
    unknown = sorted(set(options) - set(POOL_OPTIONS))
    if unknown:
        raise TypeError(f"unknown pool option(s) {unknown}; known: {sorted(POOL_OPTIONS)}")
    o = pb.PoolOptions()
    for name, value in options.items():
        if value is None:
            continue
        if name == "object_set":
            if value not in OBJECT_SETS:
                raise ValueError(f"object_set must be one of {sorted(OBJECT_SETS)}, got {value!r}")
            o.object_set = OBJECT_SETS[value]
        elif name == "split":
            if value not in SPLITS:
                raise ValueError(f"split must be one of {sorted(SPLITS)}, got {value!r}")
            o.split = SPLITS[value]
        elif name == "images":
            bad = [k for k in value if k not in IMAGE_KINDS]
            if bad or isinstance(value, str):
                raise ValueError(f"images must be a list of {list(IMAGE_KINDS)}, got {value!r}")
            o.images.extend(IMAGE_KINDS[k] for k in value)
        elif name == "grouping":
            o.grouping.CopyFrom(grouping_spec(value))
        elif POOL_OPTIONS[name] is bool:
            setattr(o, name, bool(value))
        else:
            if int(value) != value or value < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
            setattr(o, name, int(value))
    return o


def options_dict(o: pb.PoolOptions) -> dict[str, Any]:
    """The keyword arguments that give ``o`` back through ``pool_options`` (set fields only),
    e.g. to open another pool like an existing one: ``create_pool(n, **options_dict(o))``."""
    out: dict[str, Any] = {}
    names = {v: k for k, v in OBJECT_SETS.items()}, {v: k for k, v in SPLITS.items()}
    if o.object_set in names[0]:
        out["object_set"] = names[0][o.object_set]
    if o.split in names[1]:
        out["split"] = names[1][o.split]
    for name in POOL_OPTIONS:
        if name not in ("object_set", "split", "images", "grouping") and o.HasField(name):
            out[name] = getattr(o, name)
    if o.images:
        out["images"] = tuple(IMAGE_NAMES[k] for k in o.images)
    if o.HasField("grouping"):
        out["grouping"] = _grouping_tuples(o.grouping)
    return out


@dataclass
class Batch:
    """One reply of Reset or Step: observation and info arrays over the pool's envs."""

    points: np.ndarray  # float32 (B, P, 4): x, y, z in `ee`, mask (0 target, 1 obstacle)
    joints: np.ndarray  # float32 (B, 9)
    remaining: np.ndarray  # uint32 (B,)
    info: dict[str, np.ndarray]
    server_time_s: float
    # The pool's `images` option: {kind: (B, H, W[, 3])}, e.g. {"depth": ...}.
    images: dict[str, np.ndarray]
    # uint16 (B, G): the PointNet++ groups of each env's points (`pack_groups` layout), for a
    # pool created with the `grouping` option; else None.
    groups: np.ndarray | None = None
    # int64 (B,): the env of each row (0..B-1 for a whole pool; a server before 0.3.0 sends
    # none, which means that). None only in a Batch built by hand.
    env_ids: np.ndarray | None = None

    @classmethod
    def from_reply(cls, reply: pb.StepResponse) -> Batch:
        obs, inf = reply.observation, reply.info
        remaining = decode(obs.remaining)
        info = {f.name: decode(v) for f, v in inf.ListFields()}
        codes = info["termination"]
        info["termination_name"] = _TERMINATION_NAMES[
            np.minimum(codes, len(_TERMINATION_NAMES) - 1)
        ]
        return cls(
            points=decode(obs.points),
            joints=decode(obs.joints),
            remaining=remaining,
            info=info,
            server_time_s=reply.server_time_s,
            images={IMAGE_NAMES[img.kind]: decode(img.pixels) for img in reply.images},
            groups=decode(obs.groups) if obs.HasField("groups") else None,
            env_ids=(
                np.array(reply.env_ids, dtype=np.int64)
                if reply.env_ids
                else np.arange(len(remaining), dtype=np.int64)
            ),
        )


class Client:
    """A connection to an HCG server, e.g. ``Client("127.0.0.1:50051")``.

    ``timeout_s``: how long to wait for the server at start. ``deadline_s``: one deadline for
    every unary call instead of ``DEADLINES_S`` (also ``HCG_DEADLINE_S``). ``keepalive_s``: the
    ping interval (also ``HCG_KEEPALIVE_S``). ``token``: the server's shared token (default
    ``HCG_TOKEN``). ``tls_root_cert``: a PEM file (or its bytes) to trust for a TLS server
    (default ``HCG_TLS_ROOT_CERT``); ``tls_server_name`` when the certificate names another
    host than ``address``."""

    def __init__(
        self,
        address: str,
        timeout_s: float = 10.0,
        *,
        deadline_s: float | None = None,
        keepalive_s: float | None = None,
        token: str | None = None,
        tls_root_cert: str | Path | bytes | None = None,
        tls_server_name: str | None = None,
    ):
        self.address = address
        self.deadline_s = deadline_s if deadline_s is not None else _env_float("HCG_DEADLINE_S")
        keepalive_s = keepalive_s or _env_float("HCG_KEEPALIVE_S") or KEEPALIVE_S
        token = token if token is not None else os.environ.get("HCG_TOKEN", "").strip()
        self.metadata = (("authorization", f"Bearer {token}"),) if token else ()
        keepalive_ms = int(keepalive_s * 1000)
        options = _CHANNEL_OPTIONS + [
            ("grpc.keepalive_time_ms", keepalive_ms),
            ("grpc.keepalive_timeout_ms", keepalive_ms),
            # A keepalive ping joins a flow-control (BDP) ping already in flight, which is
            # timed by this instead (a minute by default).
            ("grpc.http2.ping_timeout_ms", keepalive_ms),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.max_pings_without_data", 0),
        ]
        if tls_root_cert is None:
            tls_root_cert = os.environ.get("HCG_TLS_ROOT_CERT") or None
        if tls_root_cert is None:
            self.channel = grpc.insecure_channel(address, options=options)
        else:
            if not isinstance(tls_root_cert, bytes):
                tls_root_cert = Path(tls_root_cert).read_bytes()
            if tls_server_name:
                options.append(("grpc.ssl_target_name_override", tls_server_name))
            credentials = grpc.ssl_channel_credentials(root_certificates=tls_root_cert)
            self.channel = grpc.secure_channel(address, credentials, options=options)
        self.stub = pb_grpc.SimulatorServiceStub(self.channel)
        self._hand: HandGeometry | None = None
        self._info: pb.GetServerInfoResponse | None = None
        try:
            grpc.channel_ready_future(self.channel).result(timeout=timeout_s)
        except grpc.FutureTimeoutError:
            self.channel.close()
            raise HcgError(
                grpc.StatusCode.UNAVAILABLE,
                f"no HCG server answered at {address} within {timeout_s:.0f} s "
                "(start one with `hcg-server serve`; a TLS server needs tls_root_cert=)",
                "connect",
            ) from None

    def deadline(self, method: str) -> float:
        """Seconds `method` may take before it fails with DEADLINE_EXCEEDED."""
        return self.deadline_s if self.deadline_s is not None else DEADLINES_S[method]

    def _call(self, method: str, request):
        deadline = self.deadline(method)
        try:
            return getattr(self.stub, method)(request, timeout=deadline, metadata=self.metadata)
        except grpc.RpcError as e:
            raise HcgError.from_rpc(e, method, self.address, deadline) from None

    def info(self) -> pb.GetServerInfoResponse:
        self._info = self._call("GetServerInfo", pb.GetServerInfoRequest())
        return self._info

    def capabilities(self) -> tuple[str, ...]:
        """The optional features the server lists (``GetServerInfoResponse.capabilities``),
        e.g. ``"step_env_subset"``, ``"async_step"``; empty for a server before 0.3.0. Asked
        once per client (a server's features do not change while it runs)."""
        info = self._info if self._info is not None else self.info()
        return tuple(info.capabilities)

    def require(self, name: str) -> None:
        """Raises ``HcgError`` (FAILED_PRECONDITION), naming the capability and the server's
        version, unless the server lists ``name``."""
        if name in self.capabilities():
            return
        info = self._info
        assert info is not None
        has = ", ".join(info.capabilities) or "none"
        raise HcgError(
            grpc.StatusCode.FAILED_PRECONDITION,
            f"the server at {self.address} (hcg-server {info.server_version}) lacks the "
            f"capability {name!r} (it lists: {has}); it needs a newer hcg-server",
            "GetServerInfo",
        )

    def hand(self) -> HandGeometry:
        """The Panda hand's geometry as the server simulates it (asked once per client, then
        kept: a server's hand does not change while it runs). A server older than 0.2.0 sends
        none: HcgError (FAILED_PRECONDITION)."""
        if self._hand is None:
            info = self.info()
            if not info.HasField("hand"):
                raise HcgError(
                    grpc.StatusCode.FAILED_PRECONDITION,
                    f"the server at {self.address} (hcg-server {info.server_version}) reports no "
                    "hand geometry; it needs hcg-server 0.2.0 or newer",
                    "GetServerInfo",
                )
            self._hand = HandGeometry.from_proto(info.hand)
        return self._hand

    def create_pool(
        self, num_envs: int, seed: int = 0, batch_size: int | None = None, **options: Any
    ) -> pb.CreatePoolResponse:
        """A pool of ``num_envs`` envs; ``batch_size`` (1..num_envs, default num_envs) is how
        many envs each ``recv`` returns."""
        req = pb.CreatePoolRequest(num_envs=num_envs, seed=seed, options=pool_options(**options))
        if batch_size is not None:
            req.batch_size = int(batch_size)
        return self._call("CreatePool", req)

    def close_pool(self, pool_id: str) -> None:
        self._call("ClosePool", pb.ClosePoolRequest(pool_id=pool_id))

    def reset(
        self,
        pool_id: str,
        env_ids: Sequence[int] | None = None,
        seeds: Sequence[int] | None = None,
    ) -> Batch:
        req = pb.ResetRequest(
            pool_id=pool_id,
            env_ids=[] if env_ids is None else [int(i) for i in env_ids],
            seeds=[] if seeds is None else [int(s) for s in seeds],
        )
        return Batch.from_reply(self._call("Reset", req))

    def step(
        self,
        pool_id: str,
        actions: np.ndarray,
        grasp: np.ndarray | None = None,
        env_ids: Sequence[int] | None = None,
    ) -> Batch:
        """Steps every env, or only ``env_ids`` (each at most once; ``actions`` and ``grasp``
        then have one row per listed env, and so has the batch, in that order)."""
        req = step_request(pool_id, actions, grasp, env_ids)
        return Batch.from_reply(self._call("Step", req))

    def step_async(
        self,
        pool_id: str,
        actions: np.ndarray,
        grasp: np.ndarray | None = None,
        env_ids: Sequence[int] | None = None,
    ) -> Pending:
        """``step`` that returns at once: the handle's ``result()`` waits for the batch (and
        raises its ``HcgError``). Steps of one pool run one after the other on the server (a
        pool steps one request at a time), whatever their envs; steps of two pools overlap."""
        return Pending(
            self, "Step", step_request(pool_id, actions, grasp, env_ids), Batch.from_reply
        )

    def send(
        self,
        pool_id: str,
        actions: np.ndarray,
        grasp: np.ndarray | None = None,
        env_ids: Sequence[int] | None = None,
    ) -> int:
        """Starts ``env_ids`` (default every env) on their actions and returns at once, with
        the number of the pool's envs now in flight. An env already in flight is refused
        (FAILED_PRECONDITION naming it): ``recv`` it first."""
        req = step_request(pool_id, actions, grasp, env_ids)
        return self._call("SendStep", req).in_flight

    def recv(self, pool_id: str) -> Batch:
        """The next ``batch_size`` envs to finish, first finished first (``Batch.env_ids``
        says which). Refused at once (FAILED_PRECONDITION) when fewer are in flight."""
        reply = self._call("RecvStep", pb.RecvStepRequest(pool_id=pool_id))
        return Batch.from_reply(reply)

    def save_state(self, pool_id: str, env_ids: Sequence[int] | None = None) -> list[bytes]:
        """The whole state of every env, or of ``env_ids`` (in that order), each as an opaque,
        versioned blob (docs/server.md#env-state); the server keeps nothing. An env never reset
        has none (FAILED_PRECONDITION). Needs the capability ``env_state``."""
        self.require("env_state")
        req = pb.SaveStateRequest(
            pool_id=pool_id, env_ids=[] if env_ids is None else [int(i) for i in env_ids]
        )
        return list(self._call("SaveState", req).states)

    def restore_state(
        self, pool_id: str, states: Sequence[bytes], env_ids: Sequence[int] | None = None
    ) -> Batch:
        """Puts every env, or ``env_ids``, in ``states`` (one blob of ``save_state`` per env,
        from this pool or another created with the same options) and returns their batch, as
        they were when saved; stepping them on with the same actions gives what the saved envs
        would have. A damaged blob is INVALID_ARGUMENT, one from other options FAILED_PRECONDITION;
        a refused restore changes nothing. Needs the capability ``env_state``."""
        self.require("env_state")
        req = pb.RestoreStateRequest(
            pool_id=pool_id,
            env_ids=[] if env_ids is None else [int(i) for i in env_ids],
            states=[bytes(s) for s in states],
        )
        return Batch.from_reply(self._call("RestoreState", req))

    def probe_grasp(self, pool_id: str, env_ids: Sequence[int] | None = None) -> dict[str, Any]:
        """What a grasp asked now (``step(..., grasp=...)`` on the env's next step) would end
        in, for every env or ``env_ids``, tried in the server and undone: the envs go on as if
        never probed. ``{"env_ids", "success" (bool), "termination" (names), "lifted_m"}``
        arrays in the request's order. An env whose episode is over is FAILED_PRECONDITION.
        Needs the capability ``grasp_probe``."""
        self.require("grasp_probe")
        req = pb.ProbeGraspRequest(
            pool_id=pool_id, env_ids=[] if env_ids is None else [int(i) for i in env_ids]
        )
        reply = self._call("ProbeGrasp", req)
        return {
            "env_ids": np.array(reply.env_ids, np.int64),
            "success": np.array(reply.success, bool),
            "termination": np.array([TERMINATIONS.get(t, "?") for t in reply.termination]),
            "lifted_m": np.array(reply.lifted_m, np.float64),
        }

    def stream(self) -> StepStream:
        """A bidirectional stream for pipelined steps (see ``StepStream``)."""
        return StepStream(self.stub, self.metadata, self.address)

    def render(
        self, pool_id: str, kinds: Sequence[str] = ("rgb",), env_ids: Sequence[int] | None = None
    ) -> dict[str, np.ndarray]:
        """Pictures of the envs: ``{kind: array (N, H, W[, 3])}`` for kinds among
        rgb, depth, labels, overview."""
        bad = [k for k in kinds if k not in IMAGE_KINDS]
        if bad:
            raise ValueError(f"unknown image kind(s) {bad}; known: {list(IMAGE_KINDS)}")
        req = pb.RenderRequest(
            pool_id=pool_id,
            env_ids=[] if env_ids is None else [int(i) for i in env_ids],
            kinds=[IMAGE_KINDS[k] for k in kinds],
        )
        reply = self._call("Render", req)
        return {IMAGE_NAMES[img.kind]: decode(img.pixels) for img in reply.images}

    def plan(
        self,
        pool_id: str,
        env_ids: Sequence[int] | None = None,
        time_budget_s: float | None = None,
        approach_rad: float | None = None,
        approach_lateral_m: float | None = None,
        planning_iterations: int | None = None,
    ) -> list[dict[str, Any]]:
        """The expert's plans from the envs' current states, one dict per env: ``found``,
        ``failure``, ``world_from_hand`` (K, 4, 4), ``joint_path`` (M, 7), ``actions`` (K, 6),
        ``world_from_grasp`` (4, 4), ``planning_time_s``, ``goals``. ``approach_rad`` and
        ``approach_lateral_m`` widen (or narrow) the corridor around a grasp's approach from
        which the expert goes straight on to that grasp (None: the server's 0.25 rad, 2.5 cm).

        The budget: by default the server's count of CHOMP iterations (``planner_budget()``),
        so the plans depend on the states alone; ``planning_iterations`` a count of one's own
        (1 to 480, needs the server's ``planning_iterations`` capability); ``time_budget_s``
        the wall clock instead (plans then depend on the machine's load where it binds); both:
        both bound the plan."""
        return self.plan_async(
            pool_id,
            env_ids,
            time_budget_s,
            approach_rad,
            approach_lateral_m,
            planning_iterations=planning_iterations,
        ).result()

    def plan_async(
        self,
        pool_id: str,
        env_ids: Sequence[int] | None = None,
        time_budget_s: float | None = None,
        approach_rad: float | None = None,
        approach_lateral_m: float | None = None,
        planning_iterations: int | None = None,
    ) -> Pending:
        """``plan`` without waiting: the server plans while the caller goes on (the learner
        acting beside the expert's labelling); ``.result()`` waits for the plans."""
        req = pb.PlanRequest(
            pool_id=pool_id,
            env_ids=[] if env_ids is None else [int(i) for i in env_ids],
        )
        self._budget(req, time_budget_s, planning_iterations)
        if approach_rad is not None:
            req.approach_rad = approach_rad
        if approach_lateral_m is not None:
            req.approach_lateral_m = approach_lateral_m
        return Pending(self, "Plan", req, plan_dicts)

    def planner_budget(self) -> dict[str, Any]:
        """The budget the server's expert plans with when a request names none
        (``default_planner``)."""
        return default_planner(self._info if self._info is not None else self.info())

    def _budget(self, req, time_budget_s: float | None, planning_iterations: int | None) -> None:
        """Sets a Plan or Rollout request's budget fields; a count needs a server that knows
        it (an older one would drop the field and plan by its clock)."""
        if time_budget_s is not None:
            req.time_budget_s = time_budget_s
        if planning_iterations is not None:
            self.require("planning_iterations")
            req.planning_iterations = int(planning_iterations)

    def _future(self, method: str, request):
        deadline = self.deadline(method)
        call = getattr(self.stub, method).future(request, timeout=deadline, metadata=self.metadata)
        return call, deadline

    def rollout(
        self,
        scene_seeds: Sequence[int],
        num_envs: int = 4,
        perturb_probability: float = 0.0,
        perturb_translation_m: float | None = None,
        perturb_rotation_rad: float | None = None,
        noise_seed: int = 0,
        time_budget_s: float | None = None,
        planning_iterations: int | None = None,
        probe_grasps: bool = False,
        **options: Any,
    ) -> Iterator[dict[str, Any]]:
        """Expert episodes on the seeded scenes, as they finish (not in seed order): dicts of
        per-step arrays (see ``RolloutResponse`` in the proto) plus ``scene_seed``,
        ``termination`` (a name), ``failure``, ``replans``, ``planning_time_s``. The expert's
        budget per plan as in ``plan`` (default: the server's iteration count). With
        ``probe_grasps`` every step's state is probed as ``probe_grasp`` does and the episode
        holds ``closure_success`` (T,) (capability ``grasp_probe``)."""
        if probe_grasps:
            self.require("grasp_probe")
        req = pb.RolloutRequest(
            scene_seeds=[int(s) for s in scene_seeds],
            num_envs=num_envs,
            options=pool_options(**options),
            perturb_probability=perturb_probability,
            noise_seed=noise_seed,
            probe_grasps=probe_grasps,
        )
        if perturb_translation_m is not None:
            req.perturb_translation_m = perturb_translation_m
        if perturb_rotation_rad is not None:
            req.perturb_rotation_rad = perturb_rotation_rad
        self._budget(req, time_budget_s, planning_iterations)
        try:
            for ep in self.stub.Rollout(req, metadata=self.metadata):
                yield episode_dict(ep)
        except grpc.RpcError as e:
            raise HcgError.from_rpc(e, "Rollout", self.address) from None

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


EPISODE_ARRAYS = (
    "points",
    "joints",
    "remaining",
    "expert_action",
    "expert_goal",
    "expert_grasp",
    "executed_action",
    "perturbed",
    "ee_from_plan",
    "plan_length",
    "reward",
    "done",
)
# Per-step arrays an episode holds only when asked for: closure_success (RolloutRequest.
# probe_grasps, DAgger's probed rounds).
OPTIONAL_EPISODE_ARRAYS = ("closure_success",)


def default_planner(info: pb.GetServerInfoResponse) -> dict[str, Any]:
    """The budget a server's expert plans with when a request names none:
    ``{"planner": "iterations", "planning_iterations": N}``, or, from a server before 0.4.0
    (``planning_iterations`` 0: it lacks the field), ``{"planner": "wall_clock",
    "time_budget_s": 1.0}``."""
    if info.planning_iterations > 0:
        return {"planner": "iterations", "planning_iterations": int(info.planning_iterations)}
    return {"planner": "wall_clock", "time_budget_s": 1.0}


def planner_of(budget: dict[str, Any], default: dict[str, Any]) -> dict[str, Any]:
    """The planner a request's budget keys (``time_budget_s``, ``planning_iterations``, as
    ``Client.plan``/``rollout`` take them) select on a server whose default is ``default``."""
    t, n = budget.get("time_budget_s"), budget.get("planning_iterations")
    if t is not None and n is not None:
        return {
            "planner": "iterations_and_wall_clock",
            "planning_iterations": int(n),
            "time_budget_s": float(t),
        }
    if n is not None:
        return {"planner": "iterations", "planning_iterations": int(n)}
    if t is not None:
        return {"planner": "wall_clock", "time_budget_s": float(t)}
    return dict(default)


def plan_dicts(reply: pb.PlanResponse) -> list[dict[str, Any]]:
    """A PlanResponse as ``Client.plan`` returns it: one dict per env."""
    out = []
    for p in reply.plans:
        d: dict[str, Any] = {
            "env_id": p.env_id,
            "found": p.found,
            "failure": p.failure,
            "planning_time_s": p.planning_time_s,
            "goals": p.goals,
        }
        for name in ("world_from_hand", "joint_path", "actions", "world_from_grasp"):
            d[name] = decode(getattr(p, name)) if p.found else None
        out.append(d)
    return out


class Pending:
    """A unary call under way (``Client.step_async``, ``Client.plan_async``): ``result()``
    waits for its reply (converted by ``convert``) or raises its ``HcgError``, as the blocking
    call would have."""

    def __init__(self, client: Client, method: str, request, convert):
        self._method, self._address, self._convert = method, client.address, convert
        self._call, self._deadline = client._future(method, request)

    def done(self) -> bool:
        return self._call.done()

    def result(self):
        try:
            reply = self._call.result()
        except grpc.RpcError as e:
            raise HcgError.from_rpc(e, self._method, self._address, self._deadline) from None
        return self._convert(reply)


def episode_dict(ep: pb.RolloutResponse) -> dict[str, Any]:
    d: dict[str, Any] = {
        "scene_seed": ep.scene_seed,
        "failure": ep.failure,
        "termination": TERMINATIONS.get(ep.termination, "?"),
        "steps": ep.steps,
        "replans": ep.replans,
        "planning_time_s": ep.planning_time_s,
    }
    for name in EPISODE_ARRAYS:
        d[name] = decode(getattr(ep, name))
    if ep.HasField("closure_success"):
        d["closure_success"] = decode(ep.closure_success)
    return d


def step_request(
    pool_id: str,
    actions: np.ndarray,
    grasp: np.ndarray | None,
    env_ids: Sequence[int] | None = None,
) -> pb.StepRequest:
    req = pb.StepRequest(pool_id=pool_id, actions=encode(actions, np.float32))
    if grasp is not None:
        req.grasp.CopyFrom(encode(np.asarray(grasp, dtype=bool), np.bool_))
    if env_ids is not None:
        req.env_ids.extend(int(i) for i in env_ids)
    return req


_END = object()


class StepStream:
    """Pipelined stepping over one gRPC stream: ``send`` queues a step, ``recv`` returns the
    replies in order. ``step`` is send + recv. A refused step raises ``HcgError`` from ``recv``
    and ends the stream (the pool stays usable; open a new stream)."""

    def __init__(self, stub: pb_grpc.SimulatorServiceStub, metadata=(), address: str | None = None):
        self._requests: queue.Queue = queue.Queue()
        self._address = address
        self._replies: Iterator[pb.StepResponse] = stub.StepStream(
            self._request_iter(), metadata=metadata
        )
        self._pending = 0
        self._lock = threading.Lock()

    def _request_iter(self):
        while True:
            req = self._requests.get()
            if req is _END:
                return
            yield req

    def send(
        self,
        pool_id: str,
        actions: np.ndarray,
        grasp: np.ndarray | None = None,
        env_ids: Sequence[int] | None = None,
    ) -> None:
        self._requests.put(step_request(pool_id, actions, grasp, env_ids))
        with self._lock:
            self._pending += 1

    def recv(self) -> Batch:
        with self._lock:
            if self._pending == 0:
                raise RuntimeError("recv() without a pending send()")
            self._pending -= 1
        try:
            return Batch.from_reply(next(self._replies))
        except grpc.RpcError as e:
            raise HcgError.from_rpc(e, "StepStream", self._address) from None
        except StopIteration:
            raise HcgError(
                grpc.StatusCode.UNAVAILABLE, "the server ended the stream", "StepStream"
            ) from None

    def step(
        self,
        pool_id: str,
        actions: np.ndarray,
        grasp: np.ndarray | None = None,
        env_ids: Sequence[int] | None = None,
    ) -> Batch:
        self.send(pool_id, actions, grasp, env_ids)
        return self.recv()

    def close(self) -> None:
        self._requests.put(_END)
        cancel = getattr(self._replies, "cancel", None)
        if cancel is not None:
            cancel()
