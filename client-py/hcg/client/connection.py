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
say which optional features the server has.

By default a pool belongs to the connection that created it, and is freed when that connection
closes. With a session (``Client(address, session=True)``, or ``open_session()``; capability
``sessions``) the pools created from then on belong to the session instead: every call carries
its secret (metadata ``x-hcg-session``, ``Client.session``), a background thread renews it
while the client is idle, ``reconnect()`` opens a new channel that reaches the same pools, and
another client (another process, after a crash) joins it with ``Client(address,
session=secret)``. A session without a call for its ttl expires and its pools are closed;
``close()`` ends a session this client opened.

A server that goes away (exits, restarts, or the connection drops) fails the calls in flight and
the next ones with UNAVAILABLE. With ``reconnect_s`` (or ``HCG_RECONNECT_S``; default 0: fail at
once) the client waits for it instead, with backoff, for at most that many seconds from the first
failure, and sends the call again once it answers; past that, HcgError (UNAVAILABLE) names the
address and how long it waited. Pools do not survive a restart, nor the loss of the connection
that owns them: a call on a pool this client created that the server no longer has raises
``ServerRestarted`` (an HcgError) at once, never retried; so does a Rollout or StepStream cut
mid-stream (after the wait, so the caller can go on at once), and a session the server no longer
knows. With a session and the same server, a Step, Reset, SendStep, RecvStep or RestoreState
whose reply was lost is not sent again (whether it ran is unknown): HcgError (UNAVAILABLE)."""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from hcg.client.errors import HcgError, ServerRestarted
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
    "OpenSession": 30.0,
    "RenewSession": 30.0,
    "CloseSession": 60.0,
}
# The metadata that names a session (docs/server.md#sessions).
SESSION_HEADER = "x-hcg-session"
# Seconds between keepalive pings; a ping unanswered for as long again fails the calls in
# flight (the server answers pings even while every simulation thread is busy).
KEEPALIVE_S = 20.0
# Calls not sent again after a lost connection: closing is moot (the server frees a lost
# connection's pools, and a restarted server has none).
_NOT_RESENT = frozenset({"ClosePool", "CloseSession"})
# Calls on a session's pool that change it: after a lost reply, whether they ran is unknown.
_CHANGING = frozenset({"Step", "SendStep", "RecvStep", "Reset", "RestoreState"})
# The longest pause between two tries while waiting for a server (seconds).
_MAX_BACKOFF_S = 1.0
# gRPC's own reconnect backoff (a minute and more by default) bounded to the same.
_RECONNECT_OPTIONS = [
    ("grpc.initial_reconnect_backoff_ms", 100),
    ("grpc.min_reconnect_backoff_ms", 100),
    ("grpc.max_reconnect_backoff_ms", int(_MAX_BACKOFF_S * 1000)),
]
log = logging.getLogger("hcg.client")


def _env_float(name: str) -> float | None:
    value = os.environ.get(name)
    return float(value) if value else None


OBJECT_SETS = {"procedural": pb.OBJECT_SET_PROCEDURAL, "household": pb.OBJECT_SET_HOUSEHOLD}
# "validation" (procedural only) and "fit" split the train objects (protocol 2.0).
SPLITS = {
    "train": pb.SPLIT_TRAIN,
    "test": pb.SPLIT_TEST,
    "all": pb.SPLIT_ALL,
    "validation": pb.SPLIT_VALIDATION,
    "fit": pb.SPLIT_FIT,
}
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
    host than ``address``.

    ``session``: ``True`` opens a session (``open_session``: pools belong to it, not to the
    connection), a secret string joins an open one (``join_session``), None or False keeps the
    connection rule. ``session_ttl_s``: the session's ttl (default: the server's).
    ``renew_session``: renew it from a background thread every third of its ttl, so an idle
    client keeps its pools (default True).

    ``reconnect_s``: how long a call waits for a server that went away (UNAVAILABLE: exited,
    restarted, connection refused or reset) before it fails, and the start-up wait's floor
    (default ``HCG_RECONNECT_S``, else 0: fail at once). A pool the server lost meanwhile raises
    ``ServerRestarted`` (see the module's docstring)."""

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
        session: bool | str | None = None,
        session_ttl_s: float | None = None,
        renew_session: bool = True,
        reconnect_s: float | None = None,
    ):
        self.address = address
        if reconnect_s is None:
            reconnect_s = _env_float("HCG_RECONNECT_S") or 0.0
        if reconnect_s < 0:
            raise ValueError(f"reconnect_s must be >= 0, got {reconnect_s!r}")
        self.reconnect_s = float(reconnect_s)
        # The pools this client created and has not closed: one the server no longer has was
        # lost (ServerRestarted), not mistyped.
        self._pools: set[str] = set()
        # Whether the connection was lost at least once (a restarted server's refusals).
        self._lost_connection = False
        self.session: str | None = None
        self.session_ttl_s: float | None = None
        self._owns_session = False
        self._renewer: _Renewer | None = None
        self.deadline_s = deadline_s if deadline_s is not None else _env_float("HCG_DEADLINE_S")
        keepalive_s = keepalive_s or _env_float("HCG_KEEPALIVE_S") or KEEPALIVE_S
        token = token if token is not None else os.environ.get("HCG_TOKEN", "").strip()
        self._auth = (("authorization", f"Bearer {token}"),) if token else ()
        self.metadata = self._auth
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
        if self.reconnect_s > 0:
            options += _RECONNECT_OPTIONS
        if tls_root_cert is None:
            tls_root_cert = os.environ.get("HCG_TLS_ROOT_CERT") or None
        self._credentials = None
        if tls_root_cert is not None:
            if not isinstance(tls_root_cert, bytes):
                tls_root_cert = Path(tls_root_cert).read_bytes()
            if tls_server_name:
                options.append(("grpc.ssl_target_name_override", tls_server_name))
            self._credentials = grpc.ssl_channel_credentials(root_certificates=tls_root_cert)
        self._options = options
        self._hand: HandGeometry | None = None
        self._info: pb.GetServerInfoResponse | None = None
        self._connect(timeout_s)
        if session:
            try:
                if session is True:
                    self.open_session(session_ttl_s, renew=renew_session)
                else:
                    self.join_session(str(session), renew=renew_session)
            except BaseException:
                self.channel.close()
                raise

    def _connect(self, timeout_s: float) -> None:
        """Opens ``self.channel`` (a connection of its own) and waits for the server."""
        if self._credentials is None:
            self.channel = grpc.insecure_channel(self.address, options=self._options)
        else:
            self.channel = grpc.secure_channel(self.address, self._credentials, self._options)
        self.stub = pb_grpc.SimulatorServiceStub(self.channel)
        timeout_s = max(timeout_s, self.reconnect_s)
        try:
            grpc.channel_ready_future(self.channel).result(timeout=timeout_s)
        except grpc.FutureTimeoutError:
            self.channel.close()
            raise HcgError(
                grpc.StatusCode.UNAVAILABLE,
                f"no HCG server answered at {self.address} within {timeout_s:.0f} s "
                "(start one with `hcg-server serve`; a TLS server needs tls_root_cert=)",
                "connect",
            ) from None

    def reconnect(self, timeout_s: float = 10.0) -> None:
        """Closes the channel and opens a new one (a new connection). With a session, the new
        channel reaches the session's pools; without one, the old connection's pools are freed
        by the server as that connection closes."""
        self.channel.close()
        self._connect(timeout_s)

    # -- sessions ------------------------------------------------------------------------------

    def open_session(self, ttl_s: float | None = None, *, renew: bool = True) -> str:
        """Opens a session and sends its secret on every later call of this client, so the
        pools created from now on belong to it (pools created before stay the connection's).
        ``ttl_s``: seconds it lives without a call (1 to the server's --max-session-ttl-s;
        default its --session-ttl-s). ``renew``: renew it in the background every third of
        that. Returns the secret (also ``self.session``); ``close()`` ends the session. Needs
        the capability ``sessions``."""
        self.require("sessions")
        req = pb.OpenSessionRequest()
        if ttl_s is not None:
            req.ttl_s = float(ttl_s)
        self._stop_renewing()
        self.metadata = self._auth
        reply = self._call("OpenSession", req)
        self._use_session(reply.session, reply.ttl_s, renew)
        self._owns_session = True
        return reply.session

    def join_session(self, secret: str, *, renew: bool = True) -> int:
        """Acts for an open session (its secret, from ``open_session`` of this or another
        client): its pools become reachable from this client. Returns how many it has open;
        an expired or unknown secret raises UNAUTHENTICATED. ``close()`` leaves a joined
        session open. Needs the capability ``sessions``."""
        self.require("sessions")
        self._stop_renewing()
        self.metadata = (*self._auth, (SESSION_HEADER, secret))
        try:
            reply = self._call("RenewSession", pb.RenewSessionRequest())
        except HcgError:
            self.metadata = self._auth
            raise
        self._use_session(secret, reply.ttl_s, renew)
        self._owns_session = False
        return reply.pools_open

    def renew_session(self) -> int:
        """Renews the session now (any call does); returns its pools open."""
        return self._call("RenewSession", pb.RenewSessionRequest()).pools_open

    def close_session(self) -> int:
        """Ends the session and closes its pools; returns how many. Later calls act for the
        connection again."""
        self._stop_renewing()
        closed = self._call("CloseSession", pb.CloseSessionRequest()).pools_closed
        self.metadata = self._auth
        self.session, self.session_ttl_s, self._owns_session = None, None, False
        return closed

    def _use_session(self, secret: str, ttl_s: float, renew: bool) -> None:
        self.session, self.session_ttl_s = secret, ttl_s
        self.metadata = (*self._auth, (SESSION_HEADER, secret))
        if renew:
            self._renewer = _Renewer(self, max(ttl_s / 3.0, 0.2))

    def _stop_renewing(self) -> None:
        if self._renewer is not None:
            self._renewer.stop()
            self._renewer = None

    def deadline(self, method: str) -> float:
        """Seconds `method` may take before it fails with DEADLINE_EXCEEDED."""
        return self.deadline_s if self.deadline_s is not None else DEADLINES_S[method]

    def _call(self, method: str, request, lost_at: float | None = None):
        """One unary call; a lost server is waited for (``reconnect_s``) and the call sent
        again. ``lost_at``: when the connection was lost, for a call already waited for."""
        deadline = self.deadline(method)
        while True:
            try:
                return getattr(self.stub, method)(request, timeout=deadline, metadata=self.metadata)
            except grpc.RpcError as e:
                error = HcgError.from_rpc(e, method, self.address, deadline)
            if not self._retries(error, method):
                raise self._lost(error, request) from None
            lost_at = lost_at if lost_at is not None else time.monotonic()
            self._resend_or_raise(error, method, request, lost_at)

    def _retries(self, error: HcgError, method: str) -> bool:
        """Whether a failed call waits for the server and goes again."""
        return (
            error.code == grpc.StatusCode.UNAVAILABLE
            and self.reconnect_s > 0
            and method not in _NOT_RESENT
        )

    def _resend_or_raise(self, error: HcgError, method: str, request, lost_at: float) -> None:
        """Waits for the server after ``error`` (UNAVAILABLE), then returns if ``request`` may
        go again, else raises what the caller must see."""
        self.await_server(method, lost_at, error)
        pool = getattr(request, "pool_id", "")
        if self.session is None or not pool or method not in _CHANGING:
            return
        # A session's pools outlive the connection on the same server: did this one run?
        try:
            self.renew_session()
        except ServerRestarted:
            raise
        except HcgError as renew_error:
            raise self._lost(renew_error, request) from None
        raise HcgError(
            grpc.StatusCode.UNAVAILABLE,
            f"the connection to the HCG server at {self.address} was lost during {method} on "
            f"{pool}; the server answers again and the session's pools live on, but whether "
            f"this {method} ran is unknown (its reply was lost), so it was not sent again",
            method,
        )

    def await_server(self, method: str, lost_at: float, error: HcgError | None = None) -> float:
        """Waits, with backoff, until the server answers again, at most ``reconnect_s`` from
        ``lost_at`` (``time.monotonic()``); returns the seconds since ``lost_at``. Past the bound:
        HcgError (UNAVAILABLE) naming the address and the wait."""
        self._lost_connection = True
        self._info = None  # a restarted server may be another version
        log.warning(
            "lost the HCG server at %s during %s; waiting up to %g s for it to answer again",
            self.address,
            method,
            self.reconnect_s,
        )
        pause = 0.05
        while True:
            waited = time.monotonic() - lost_at
            left = self.reconnect_s - waited
            if left <= 0:
                cause = f" (first: {error.message})" if error is not None else ""
                raise HcgError(
                    grpc.StatusCode.UNAVAILABLE,
                    f"no HCG server answered at {self.address} for {waited:.1f} s after "
                    f"{method} lost it (reconnect_s={self.reconnect_s:g}, or HCG_RECONNECT_S: "
                    f"how long to wait){cause}",
                    method,
                ) from None
            time.sleep(min(pause, left))
            pause = min(pause * 2, _MAX_BACKOFF_S)
            ready = grpc.channel_ready_future(self.channel)
            try:
                ready.result(timeout=max(left - pause, 0.01))
            except grpc.FutureTimeoutError:
                ready.cancel()  # its polling thread ends
                continue
            waited = time.monotonic() - lost_at
            log.warning(
                "the HCG server at %s answers again after %.1f s; %s goes on",
                self.address,
                waited,
                method,
            )
            return waited

    def _lost(self, error: HcgError, request) -> HcgError:
        """``error``, or ServerRestarted where it shows that the server lost this client's
        pool or session."""
        pool = getattr(request, "pool_id", "")
        if error.code == grpc.StatusCode.NOT_FOUND and pool in self._pools:
            return ServerRestarted(
                error.code,
                f"the HCG server at {self.address} no longer has {pool}, which this client "
                "created and did not close: the server restarted, or the connection that "
                "owned the pool dropped, or it was closed idle; its envs are gone, so create "
                f"a new pool with explicit seeds and redo the work in flight ({error.message})",
                error.method,
                error.field_violations,
            )
        if (
            error.code == grpc.StatusCode.UNAUTHENTICATED
            and self.session is not None
            and (self._lost_connection or pool in self._pools)
        ):
            return ServerRestarted(
                error.code,
                f"the HCG server at {self.address} no longer knows this client's session (it "
                "restarted, or the session expired) and its pools are gone: open a new one and "
                f"redo the work in flight ({error.message})",
                error.method,
                error.field_violations,
            )
        return error

    def _cut(self, method: str, error: HcgError, lost_at: float, detail: str) -> HcgError:
        """For a stream cut by a lost connection: waits for the server (``reconnect_s``), then
        ServerRestarted; without ``reconnect_s``, ``error``."""
        if not self._retries(error, method):
            return error
        self.await_server(method, lost_at, error)
        return ServerRestarted(
            error.code,
            f"the {method} stream to the HCG server at {self.address} was cut (the server "
            f"went away); it answers again: {detail} ({error.message})",
            method,
        )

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
        created = self._call("CreatePool", req)
        self._pools.add(created.pool_id)
        return created

    def close_pool(self, pool_id: str) -> None:
        """Closes a pool; one the server lost already (``ServerRestarted``) is gone."""
        try:
            self._call("ClosePool", pb.ClosePoolRequest(pool_id=pool_id))
        except ServerRestarted:
            pass
        self._pools.discard(pool_id)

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
        never probed. ``{"env_ids", "success" (bool), "termination" (names), "lifted_m",
        "tried"}`` arrays in the request's order (a target out of the fingers' reach is a
        failed grasp without simulating it: ``tried`` False). An env whose episode is over is
        FAILED_PRECONDITION. Needs the capability ``grasp_probe``."""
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
            "tried": np.array(reply.tried, bool),
        }

    def stream(self) -> StepStream:
        """A bidirectional stream for pipelined steps (see ``StepStream``)."""
        return StepStream(self.stub, self.metadata, self.address, client=self)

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
        lost_at = None
        while True:
            sent = 0
            try:
                for ep in self.stub.Rollout(req, metadata=self.metadata):
                    sent += 1
                    yield episode_dict(ep)
                return
            except grpc.RpcError as e:
                error = HcgError.from_rpc(e, "Rollout", self.address)
            lost_at = lost_at if lost_at is not None else time.monotonic()
            if sent == 0 and self._retries(error, "Rollout"):
                # Nothing came: the stream goes again once the server answers.
                self.await_server("Rollout", lost_at, error)
                continue
            raise self._cut(
                "Rollout",
                error,
                lost_at,
                f"{sent} of its {len(req.scene_seeds)} episodes came; ask again for the rest",
            ) from None

    def close(self, end_session: bool | None = None) -> None:
        """Closes the channel. ``end_session`` (default: whether this client opened the
        session) first ends the session and closes its pools; False leaves it to another client
        (``join_session``) or to its expiry."""
        self._stop_renewing()
        if self.session is not None and (
            self._owns_session if end_session is None else end_session
        ):
            try:
                self.close_session()
            except (HcgError, ValueError):  # gone already, or the channel was closed
                pass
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


class _Renewer:
    """Renews a client's session every ``every_s`` seconds on a daemon thread until stopped
    or the session is gone (a failed renewal is left for the client's next call to report)."""

    def __init__(self, client: Client, every_s: float):
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(client, every_s), name="hcg-session-renew", daemon=True
        )
        self._thread.start()

    def _run(self, client: Client, every_s: float) -> None:
        while not self._stop.wait(every_s):
            try:
                client.renew_session()
            except HcgError as e:
                if e.code == grpc.StatusCode.UNAUTHENTICATED:
                    return
            except ValueError:  # the channel was closed (reconnect): try again next time
                pass

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)


class Pending:
    """A unary call under way (``Client.step_async``, ``Client.plan_async``): ``result()``
    waits for its reply (converted by ``convert``) or raises its ``HcgError``, as the blocking
    call would have."""

    def __init__(self, client: Client, method: str, request, convert):
        self._method, self._address, self._convert = method, client.address, convert
        self._client, self._request = client, request
        self._call, self._deadline = client._future(method, request)

    def done(self) -> bool:
        return self._call.done()

    def result(self):
        try:
            reply = self._call.result()
        except grpc.RpcError as e:
            error = HcgError.from_rpc(e, self._method, self._address, self._deadline)
            client = self._client
            if not client._retries(error, self._method):
                raise client._lost(error, self._request) from None
            # The server went away: wait for it and go again as a blocking call.
            lost_at = time.monotonic()
            client._resend_or_raise(error, self._method, self._request, lost_at)
            reply = client._call(self._method, self._request, lost_at)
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

    def __init__(
        self,
        stub: pb_grpc.SimulatorServiceStub,
        metadata=(),
        address: str | None = None,
        client: Client | None = None,
    ):
        self._requests: queue.Queue = queue.Queue()
        self._address = address
        # Its client waits for a lost server (reconnect_s) before the stream's error.
        self._client = client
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
            error = HcgError.from_rpc(e, "StepStream", self._address)
        except StopIteration:
            raise HcgError(
                grpc.StatusCode.UNAVAILABLE, "the server ended the stream", "StepStream"
            ) from None
        if self._client is None:
            raise error
        raise self._client._cut(
            "StepStream",
            error,
            time.monotonic(),
            "its pool is gone; create a new pool and a new stream",
        )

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
