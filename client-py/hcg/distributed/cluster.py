"""Ray Core plumbing: connecting the driver, actors that find their node's server, and the
driver's work loop that keeps every actor busy and survives lost nodes.

The loop (``run_on_actors``) hands out work items (chunks of seeds, evaluation units), at most
``inflight`` per actor, and records each result once, as it arrives. An actor whose node (its
raylet, its server) dies fails its in-flight calls within about a second of Ray noticing; those
items go back to the front of the queue for the other actors, and a replacement actor is asked
for (Ray places it on any node with a free ``hcg_slot``, a restarted node included). A call
that fails because the node's server went away is retried the same way, and that actor gets no
more work until its server answers SERVING again (the launcher restarts it; if it does not come
back, the actor is replaced). Any other error stops the run: running it again would fail again."""

from __future__ import annotations

import os
import time
from collections import Counter, deque
from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass, field
from typing import Any

import grpc
import ray

from hcg.client.errors import HcgError
from hcg.client.health import wait_until_serving
from hcg.distributed.node import PORT_LABEL, SLOT

# Server errors a call on another actor (or after the server's restart) may not meet again.
RETRYABLE_CODES = {
    grpc.StatusCode.UNAVAILABLE,
    grpc.StatusCode.CANCELLED,
    grpc.StatusCode.DEADLINE_EXCEEDED,
    grpc.StatusCode.RESOURCE_EXHAUSTED,
}


def connect(address: str) -> None:
    """Joins the cluster at ``address`` (``HOST:PORT`` of its head) as a driver, once."""
    if not ray.is_initialized():
        ray.init(address=address, logging_level="WARNING", log_to_driver=False)


def cluster_slots() -> int:
    """``hcg_slot`` units the cluster offers now (one actor each)."""
    return int(ray.cluster_resources().get(SLOT, 0))


class ServerActor:
    """Base of the actors that use their node's server: ``self.address`` is
    ``127.0.0.1:<hcg-port>`` of the node the actor landed on, healthy when ``__init__`` ends."""

    def __init__(self, wait_s: float = 60.0):
        context = ray.get_runtime_context()
        port = context.get_node_labels().get(PORT_LABEL)
        if port is None:
            raise RuntimeError(
                f"this Ray node has no {PORT_LABEL!r} label (start nodes with "
                "`python -m hcg node start`)"
            )
        self.address = f"127.0.0.1:{port}"
        self.node_id = context.get_node_id()
        self.wait_s = wait_s
        wait_until_serving(self.address, wait_s)

    def ready(self) -> dict:
        return {"address": self.address, "node_id": self.node_id, "pid": os.getpid()}

    def serving(self) -> str:
        """The server's address once it answers SERVING again (after a launcher restart)."""
        wait_until_serving(self.address, self.wait_s)
        return self.address


def actor_class(cls: type, max_concurrency: int = 1):
    """``cls`` as a Ray actor on one ``hcg_slot``, no CPU reserved (the server simulates; the
    actor waits on it), never restarted by Ray (the work loop replaces lost actors)."""
    return ray.remote(
        num_cpus=0, resources={SLOT: 1}, max_restarts=0, max_concurrency=max_concurrency
    )(cls)


_END = object()


@dataclass
class RunStats:
    """What the work loop saw: ``events`` are (seconds since start, what happened)."""

    items: int = 0
    actors_started: int = 0
    actors_lost: int = 0
    reissued: int = 0
    by_node: Counter = field(default_factory=Counter)  # items finished per Ray node id
    events: list[tuple[float, str]] = field(default_factory=list)
    wall_s: float = 0.0


def retryable(error: BaseException) -> bool:
    """An actor or node lost, or its server gone or busy: worth running elsewhere or again."""
    if isinstance(error, ray.exceptions.RayActorError | ray.exceptions.ObjectLostError):
        return True
    cause = getattr(error, "cause", None) or error
    if isinstance(cause, HcgError):
        return cause.code in RETRYABLE_CODES
    return isinstance(cause, TimeoutError | ConnectionError)


def run_on_actors(
    spawn: Callable[[], Any],
    items: Iterable[Hashable],
    call: Callable[[Any, Hashable], Any],
    on_result: Callable[[Hashable, Any], None],
    *,
    actors: int,
    inflight: int = 1,
    max_attempts: int = 4,
    wait_s: float = 120.0,
    on_event: Callable[[str], None] | None = None,
) -> RunStats:
    """Runs ``call(actor, item)`` (returning an ObjectRef) for every item on up to ``actors``
    actors made by ``spawn()``, ``inflight`` calls per actor, and passes each result to
    ``on_result(item, value)`` exactly once. ``items`` is read lazily, one item each time an
    actor is free (a generator can stop once the results so far are enough). Lost items are
    re-issued (at most ``max_attempts`` tries each); raises if no actor is ready for
    ``wait_s`` while work is left, or on an error that is not ``retryable``. Every actor is
    killed at the end."""
    started = time.monotonic()
    stats = RunStats()
    source = iter(items)  # read as actors free up: a generator may decide when to stop
    exhausted = False
    queue: deque = deque()  # items to run again, before new ones
    attempts: Counter = Counter()
    starting: dict[Any, Any] = {}  # ready() ref -> actor not yet placed or initialised
    free: dict[Any, int] = {}  # ready actor -> calls it may take
    running: dict[Any, tuple[Any, Hashable]] = {}  # call ref -> (actor, item)
    recovering: dict[Any, Any] = {}  # serving() ref -> actor whose server failed a call
    lost: set = set()
    node_of: dict[Any, str] = {}
    respawn_at: list[float] = []  # when to ask again for actors that failed to start
    every: list[Any] = []

    def event(text: str) -> None:
        stats.events.append((time.monotonic() - started, text))
        if on_event is not None:
            on_event(text)

    def start_actor() -> None:
        actor = spawn()
        every.append(actor)
        starting[actor.ready.remote()] = actor
        stats.actors_started += 1

    def lose(actor, error: BaseException) -> None:
        if actor in lost:
            return
        lost.add(actor)
        free.pop(actor, None)
        stats.actors_lost += 1
        event(f"actor lost ({type(error).__name__}); asking for a replacement")
        ray.kill(actor, no_restart=True)
        start_actor()

    def pause(actor) -> None:
        """Its server failed: no new work until it answers SERVING again (``serving``)."""
        if actor in free:
            del free[actor]
            recovering[actor.serving.remote()] = actor

    def requeue(item, error: BaseException) -> None:
        attempts[item] += 1
        if attempts[item] >= max_attempts:
            raise RuntimeError(f"{item!r} failed {attempts[item]} times; last: {error}") from error
        queue.appendleft(item)
        stats.reissued += 1
        event(f"re-issuing {item!r} ({type(error).__name__})")

    for _ in range(actors):
        start_actor()
    idle_since = time.monotonic()
    try:
        while not (exhausted and not queue and not running):
            while respawn_at and respawn_at[0] <= time.monotonic():
                respawn_at.pop(0)
                start_actor()
            for actor in list(free):
                while free.get(actor, 0) > 0:
                    if queue:
                        item = queue.popleft()
                    elif not exhausted:
                        item = next(source, _END)
                        if item is _END:
                            exhausted = True
                            break
                        stats.items += 1
                    else:
                        break
                    running[call(actor, item)] = (actor, item)
                    free[actor] -= 1
            if not running and time.monotonic() - idle_since > wait_s:
                raise RuntimeError(
                    f"no actor became ready in {wait_s:g} s: are there nodes with {SLOT} "
                    "(python -m hcg node start) and healthy servers?"
                )
            waiting = list(running) + list(starting) + list(recovering)
            if not waiting:  # only actors to ask for again, later
                time.sleep(0.2)
                continue
            ready, _ = ray.wait(waiting, num_returns=1, timeout=1.0)
            for ref in ready:
                if ref in recovering:
                    actor = recovering.pop(ref)
                    try:
                        ray.get(ref)
                    except Exception as e:  # the server did not come back, or the node went
                        lose(actor, e)
                        continue
                    if actor not in lost:
                        busy = sum(1 for a, _ in running.values() if a is actor)
                        free[actor] = inflight - busy
                        event("an actor's server is serving again")
                    continue
                if ref in starting:
                    actor = starting.pop(ref)
                    try:
                        where = ray.get(ref)
                    except Exception as e:  # it never came up: its node is gone or unhealthy
                        event(f"an actor failed to start ({type(e).__name__}); retrying in 2 s")
                        ray.kill(actor, no_restart=True)
                        respawn_at.append(time.monotonic() + 2.0)
                        continue
                    free[actor] = inflight
                    node_of[actor] = where["node_id"]
                    event(f"actor ready on {where['address']} (node {where['node_id'][:8]})")
                    continue
                actor, item = running.pop(ref)
                try:
                    value = ray.get(ref)
                except Exception as e:
                    if not retryable(e):
                        raise
                    if isinstance(e, ray.exceptions.RayActorError):
                        lose(actor, e)
                    else:
                        pause(actor)
                    requeue(item, e)
                    continue
                on_result(item, value)
                stats.by_node[node_of.get(actor, "?")] += 1
                if actor in free:
                    free[actor] += 1
            if running:
                idle_since = time.monotonic()
    finally:
        for actor in every:
            ray.kill(actor, no_restart=True)
        stats.wall_s = time.monotonic() - started
    return stats
