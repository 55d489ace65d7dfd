"""HCG's env step written with MuJoCo's official Python bindings, beside `hcg-server bench`.

What one env step does here, as HCG's does it (server/core/src/env/: arm.rs, observe.rs):
  IK: damped least squares on a scratch MjData toward the hand moved by a small action;
  physics: the arm's position targets ramped over `substeps` MuJoCo steps (5 ms each), with a
    contact check after every substep;
  render: depth + segmentation of the 224x224 wrist camera through MuJoCo's OSMesa renderer,
    robot collision geoms and objects only (geom groups 1 and 2), as HCG draws them;
  cloud: numpy back-projection of target and obstacle pixels, random thinning to 4x the budget,
    farthest-point sampling (256 target + 256 obstacle points a frame), aggregation in the world
    frame and a 4096-point observation in the hand frame.
The scenes are HCG's own: `hcg-server snapshot` writes each seed's compiled MJCF (the Panda
from the pinned meshes in .deps, the table, the same obstacles) and its state, so both sides
step the same models.

Install the pinned bindings into the project's venv first (MuJoCo 3.17.0 is the library the
server links; PyOpenGL gives MuJoCo's Python renderer its OSMesa backend):

    .venv/bin/pip install mujoco==3.17.0 PyOpenGL==4.0.0
    .venv/bin/python benchmarks/mujoco_python_peer.py --envs 4 --steps 60

It runs `hcg-server bench --envs N --steps S --threads 1` (the binary in $HCG_SERVER_BIN, else
target/release/hcg-server) and prints both per-step costs in one Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("LP_NUM_THREADS", "0")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIZE = 224
FOV_DEG = 90.0
NEAR_M, FAR_M = 0.035, 2.0
SUBSTEPS = 30
FRAME_POINTS = 512
NUM_POINTS, MAX_TARGET = 4096, 1024
ARM = [f"joint{i}" for i in range(1, 8)]


def server_bin() -> str:
    return os.environ.get("HCG_SERVER_BIN", str(ROOT / "target/release/hcg-server"))


class PeerEnv:
    def __init__(self, scene_dir: Path, seed: int) -> None:
        self.model = mujoco.MjModel.from_xml_path(str(scene_dir / "scene.xml"))
        self.data = mujoco.MjData(self.model)
        self.scratch = mujoco.MjData(self.model)
        self.data.qpos[:] = json.loads((scene_dir / "qpos.json").read_text())
        mujoco.mj_forward(self.model, self.data)
        m = self.model
        self.qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM])
        self.dadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM])
        self.act = np.array([m.actuator(f"act_{j}").id for j in ARM])
        self.hand = m.body("hand").id
        self.cam = m.camera("wrist").id
        body_root = m.body("link0").id
        robot = {b for b in range(m.nbody) if _is_descendant(m, b, body_root)}
        objs = [m.body(f"object{i}").id for i in range(32) if _has_body(m, f"object{i}")]
        self.geom_label = np.full(m.ngeom + 1, 3, dtype=np.uint8)
        for g in range(m.ngeom):
            b = m.geom_bodyid[g]
            if b in robot:
                self.geom_label[g] = 2
            elif objs and b == objs[0]:
                self.geom_label[g] = 0
            elif b in objs:
                self.geom_label[g] = 1
        self.robot_geom = np.isin(m.geom_bodyid, list(robot))
        self.renderer = mujoco.Renderer(m, SIZE, SIZE)
        self.opt = mujoco.MjvOption()
        self.opt.geomgroup[:] = [0, 1, 1, 0, 0, 0]
        self.rng = np.random.default_rng(seed)
        self.target_world = np.zeros((0, 3), np.float32)
        self.obstacle_world = np.zeros((0, 3), np.float32)
        f = SIZE / 2 / np.tan(np.radians(FOV_DEG) / 2)
        c = (SIZE - 1) / 2
        u, v = np.meshgrid(np.arange(SIZE), np.arange(SIZE))
        self.ray_x = ((u - c) / f).ravel()
        self.ray_y = ((v - c) / f).ravel()
        self.t = {"ik": 0.0, "physics": 0.0, "render": 0.0, "cloud": 0.0, "total": 0.0}
        self.steps = 0
        self.contacts = 0

    def ik(self, goal_pos: np.ndarray, goal_mat: np.ndarray) -> np.ndarray:
        m, d = self.model, self.scratch
        d.qpos[:] = self.data.qpos
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        q = d.qpos[self.qadr].copy()
        for _ in range(20):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            pos, mat = d.xpos[self.hand], d.xmat[self.hand].reshape(3, 3)
            err_p = goal_pos - pos
            r = goal_mat @ mat.T
            err_r = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
            err = np.concatenate([err_p, err_r])
            if np.linalg.norm(err) < 1e-4:
                break
            mujoco.mj_jacBody(m, d, jacp, jacr, self.hand)
            j = np.vstack([jacp[:, self.dadr], jacr[:, self.dadr]])
            dq = j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(6), err)
            q = q + dq
            d.qpos[self.qadr] = q
        return q

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.renderer
        r.enable_depth_rendering()
        r.update_scene(self.data, camera=self.cam, scene_option=self.opt)
        depth = r.render().copy()
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        r.update_scene(self.data, camera=self.cam, scene_option=self.opt)
        seg = r.render()
        r.disable_segmentation_rendering()
        objid, objtype = seg[..., 0], seg[..., 1]
        geom = np.where(objtype == int(mujoco.mjtObj.mjOBJ_GEOM), objid, m_last(self.geom_label))
        labels = self.geom_label[geom]
        labels[depth >= FAR_M] = 3
        return depth.ravel(), labels.ravel()

    def add_cloud(self, depth: np.ndarray, labels: np.ndarray) -> None:
        pos = self.data.cam_xpos[self.cam]
        mat = self.data.cam_xmat[self.cam].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        added_target = 0
        for label, budget in ((0, FRAME_POINTS // 2), (1, None)):
            budget = budget if budget is not None else FRAME_POINTS - added_target
            idx = np.flatnonzero((labels == label) & (depth > 0))
            if idx.size == 0 or budget == 0:
                continue
            if idx.size > 4 * budget:
                idx = self.rng.choice(idx, 4 * budget, replace=False)
            z = depth[idx]
            cam = np.stack([self.ray_x[idx] * z, self.ray_y[idx] * z, z], axis=1)
            world = (cam @ mat.T + pos).astype(np.float32)
            picked = fps(world, min(budget, len(world)), int(self.rng.integers(len(world))))
            if label == 0:
                self.target_world = np.concatenate([self.target_world, picked])
                added_target = len(picked)
            else:
                self.obstacle_world = np.concatenate([self.obstacle_world, picked])

    def observe(self) -> np.ndarray:
        hand_pos = self.data.xpos[self.hand]
        hand_mat = self.data.xmat[self.hand].reshape(3, 3)
        nt, no = len(self.target_world), len(self.obstacle_world)
        kt = min(MAX_TARGET, nt)
        ti = self.rng.choice(nt, kt, replace=False) if nt else np.zeros(0, int)
        rest = NUM_POINTS - kt
        oi = self.rng.choice(no, rest, replace=no < rest) if no else np.zeros(0, int)
        pts = np.concatenate([self.target_world[ti], self.obstacle_world[oi]])
        ee = (pts - hand_pos) @ hand_mat
        mask = np.concatenate([np.zeros(kt), np.ones(len(oi))])
        return np.concatenate([ee, mask[:, None]], axis=1).astype(np.float32)

    def step(self, action: np.ndarray) -> None:
        t0 = time.perf_counter()
        d = self.data
        q_now = d.qpos[self.qadr].copy()
        goal_pos = d.xpos[self.hand] + d.xmat[self.hand].reshape(3, 3) @ action[:3]
        goal_mat = d.xmat[self.hand].reshape(3, 3)
        q_goal = self.ik(goal_pos, goal_mat)
        t1 = time.perf_counter()
        ramp = max(SUBSTEPS * 0.5, 1.0)
        for k in range(SUBSTEPS):
            s = min((k + 1) / ramp, 1.0)
            s = s * s * (3 - 2 * s)
            d.ctrl[self.act] = q_now + s * (q_goal - q_now)
            mujoco.mj_step(self.model, d)
            # A robot-scene contact would end HCG's episode; the peer counts it and steps on.
            if d.ncon:
                g1, g2 = d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]
                self.contacts += int(np.any(self.robot_geom[g1] != self.robot_geom[g2]))
        t2 = time.perf_counter()
        depth, labels = self.render()
        t3 = time.perf_counter()
        self.add_cloud(depth, labels)
        self.observe()
        t4 = time.perf_counter()
        for k, v in (
            ("ik", t1 - t0),
            ("physics", t2 - t1),
            ("render", t3 - t2),
            ("cloud", t4 - t3),
            ("total", t4 - t0),
        ):
            self.t[k] += v
        self.steps += 1


def m_last(a: np.ndarray) -> int:
    return len(a) - 1


def _has_body(m, name: str) -> bool:
    try:
        m.body(name)
        return True
    except KeyError:
        return False


def _is_descendant(m, b: int, root: int) -> bool:
    while b > 0:
        if b == root:
            return True
        b = m.body_parentid[b]
    return False


def fps(points: np.ndarray, k: int, start: int) -> np.ndarray:
    dist = np.full(len(points), np.inf, np.float32)
    out = np.empty(k, int)
    cur = start
    for i in range(k):
        out[i] = cur
        dist = np.minimum(dist, ((points - points[cur]) ** 2).sum(axis=1))
        cur = int(dist.argmax())
    return points[out]


# Untimed steps before timing, as many as `hcg-server bench` takes.
WARMUP_STEPS = 5


def run_peer(envs: int, steps: int) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        peers = []
        for i in range(envs):
            out = Path(tmp) / f"s{i}"
            subprocess.run(
                [server_bin(), "snapshot", "--seed", str(100 + i), "--out", str(out)],
                check=True,
                capture_output=True,
            )
            peers.append(PeerEnv(out, i))
        rng = np.random.default_rng(0)
        for step in range(WARMUP_STEPS + steps):
            if step == WARMUP_STEPS:
                # As `hcg-server bench` does: the first frames of a GL context are not timed.
                for p in peers:
                    p.t = dict.fromkeys(p.t, 0.0)
                    p.steps = 0
            for p in peers:
                p.step(rng.uniform(-0.01, 0.01, 6))
        for p in peers:
            p.renderer.close()
    n = sum(p.steps for p in peers)
    return {k: 1e3 * sum(p.t[k] for p in peers) / n for k in peers[0].t}


# Our bench's column for each part both sides time.
COLUMNS = {"physics": "physics", "ik": "IK", "render": "render", "cloud": "cloud"}


def run_ours(envs: int, steps: int) -> dict[str, float]:
    """Our one-thread row of `hcg-server bench`, by its column names. The bench's scripted policy
    grasps once an episode; the peer never grasps, so the grasp's close and lift (its own
    column) is left out of our whole step here: both sides then do the same work per step."""
    out = subprocess.run(
        [server_bin(), "bench", "--envs", str(envs), "--steps", str(steps), "--threads", "1"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    lines = out.splitlines()
    header = next(line for line in lines if line.startswith("| threads | physics |"))
    names = [c.strip() for c in header.strip("|").split("|")]
    row = next(line for line in lines if re.match(r"\| 1 \| [0-9.]+ \|", line))
    cells = dict(zip(names, (c.strip() for c in row.strip("|").split("|")), strict=True))
    v = {k: float(cells[c]) for k, c in COLUMNS.items()}
    v["grasp"] = float(cells["grasp"])
    v["total"] = float(cells["whole step"]) - v["grasp"]
    return v


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=1, help="runs of each side; medians are printed")
    a = ap.parse_args()
    ours, peer = [], []
    for _ in range(a.repeats):
        ours.append(run_ours(a.envs, a.steps))
        peer.append(run_peer(a.envs, a.steps))
    med = lambda rs, k: statistics.median(r[k] for r in rs)  # noqa: E731
    print(
        f"Per env step, one core (ms, median of {a.repeats}; {a.envs} envs x {a.steps} steps; "
        f"mujoco {mujoco.__version__}, {SUBSTEPS} substeps of 5 ms, {SIZE}x{SIZE} depth + labels)\n"
    )
    print("| recipe | physics | IK | render | cloud | whole step |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, rs in (("HCG (`hcg-server bench`)", ours), ("MuJoCo Python bindings + numpy", peer)):
        print(
            f"| {name} | "
            + " | ".join(f"{med(rs, k):.2f}" for k in ("physics", "ik", "render", "cloud", "total"))
            + " |"
        )
    print(
        f"\nHCG's whole step leaves out its grasps (close and lift, {med(ours, 'grasp'):.2f} ms "
        "per step averaged over the bench's episodes): the peer never grasps."
    )
    print(f"HCG is {med(peer, 'total') / med(ours, 'total'):.1f}x faster per env step on one core.")


if __name__ == "__main__":
    sys.exit(main())
