"""The native engine: the physics study's scenes in CPU MuJoCo, stepped in worker processes.

The same scenes as MJX (`scene.randomize` of the same keys, each compiled as its own MuJoCo
model by `compile_scene`, so that every derived quantity of a randomised size or mass is exact),
the same push plan (`env.PushSetup.plan`), the same controller law and force filter
(`sims.physics.control`) and the same camera model (`mujoco.mj_multiRay`, then
`camera.image_from_hits`). Perception and the planner stay in JAX, batched across scenes
(`sims.physics.loop`'s stages); only physics and ray casting run here.

    world = World(cfg, params, workers=2)   # params: a batch of `scene.SceneParams` (numpy)
    world.cast(poses, rays)                 # (n, V, P) hit distances and geoms
    metrics = world.push(waypoints)         # (n, W, J) joint waypoints of one push per scene
    world.frames()                          # body poses; world.state() / world.restore(s)

MuJoCo's Python bindings hold the GIL while stepping (measured: two threads step no faster than
one), so scenes run in processes: `workers` processes each own a fixed block of scenes, all of
whose scenes step in lockstep under one controller call per physics step. Each scene's result
depends on that scene alone, so any number of workers gives the same numbers.

Divergence: MuJoCo's automatic reset is disabled, so an unstable state is never silently replaced
by the model's initial one; a scene is `unstable` when any velocity exceeds `max_speed`, is not
finite, or MuJoCo warned of a bad acceleration. An unstable scene stops stepping (its state stays
as it was when detected) and stays marked.
"""

from __future__ import annotations

import functools
import os
import pickle
import signal
import subprocess
import sys
import time
import traceback
import weakref
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from robots import description, kinematics
from sims.physics import camera, control, loop, scene
from sims.physics.env import EnvConfig, PushSetup, configure_model

__all__ = [
    "SCENE_BLOCK", "SOLVER", "NativeEnv", "NativeLoop", "Scenes", "Snapshot", "World", "compile_scene",
    "default_workers", "split_scenes",
]  # fmt: skip

# Solver settings of the native engine (MJX keeps the MJCF's 6 iterations for speed): converged
# contact forces. Not needed for stability: with exactly compiled scenes 6 iterations diverged in
# none of 200 scenes x 5 pushes either (docs/physics.md, "A world that does not blow up").
SOLVER = {"iterations": 50, "ls_iterations": 20}


def default_workers() -> int:
    """Every core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def compile_scene(cfg: EnvConfig, params: scene.SceneParams, arm=None) -> mujoco.MjModel:
    """The MuJoCo model of one randomised scene (`params`: one scene's `SceneParams`, numpy) with
    `arm` (a `robots.description.Arm`, name or path; default the PA-10, the physics study's).

    Sizes, densities, friction and colours are written into the scene's MJCF (through
    `mujoco.MjSpec`) and compiled, so that MuJoCo derives masses, inertias, bounding volumes and
    the solver's reference weights from them, as for any model (writing randomised sizes into an
    already compiled model leaves those at their nominal values, and scenes diverged:
    docs/physics.md, "A world that does not blow up"). The masses, inertias and derived weights
    come out as `scene.randomize` computes them for MJX (a test checks every field).
    """
    arm = description.load(arm if arm is not None else "pa10")
    nominal, info = _nominal(cfg.objects, arm.asset)
    spec = mujoco.MjSpec.from_string(scene.scene_xml(cfg.objects, arm))
    scale = np.asarray(params.scale, float)
    for o in range(info.num_objects):
        name, s = f"object{o + 1}", float(scale[o])
        root = nominal.body(name).id
        factor = float(params.body_mass[root]) / (float(nominal.body_mass[root]) * s**3)
        for p in range(len(scene.KINDS[info.kinds[o]])):
            g = spec.geom(f"{name}_part{p + 1}")
            gid = nominal.geom(f"{name}_part{p + 1}").id
            if g.type == mujoco.mjtGeom.mjGEOM_CAPSULE:
                g.fromto = np.asarray(g.fromto) * s
                g.size = np.asarray(g.size) * np.array([s, 1.0, 1.0])
            else:
                g.size = np.asarray(g.size) * s
                g.pos = np.asarray(g.pos) * s
            g.density = g.density * factor
            g.friction = np.array([float(params.geom_friction[gid, 0]), *np.asarray(g.friction)[1:]])
            g.rgba = np.asarray(params.geom_rgba[gid], float)
        if info.kinds[o] == "hinged":
            child = spec.body(f"{name}_b")
            child.pos = np.asarray(child.pos) * s
    spec.geom("table").rgba = np.asarray(params.geom_rgba[info.table_geom], float)
    model = spec.compile()
    configure_model(model, info, cfg)
    model.opt.iterations = SOLVER["iterations"]
    model.opt.ls_iterations = SOLVER["ls_iterations"]
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    return model


@functools.lru_cache(maxsize=4)
def _nominal(objects: int, asset: str = description.ASSET):
    """The nominal scene model and its `SceneInfo` (compiled once per object count and arm)."""
    return scene.make_scene(objects, asset)


def split_scenes(params: scene.SceneParams) -> list[scene.SceneParams]:
    """A batch of `SceneParams` (leading scene axis) as one NumPy `SceneParams` per scene."""
    n = int(np.asarray(params.qpos).shape[0])
    return [scene.SceneParams(*(np.asarray(x)[i] for x in params)) for i in range(n)]


STATE = mujoco.mjtState.mjSTATE_INTEGRATION
_BAD_QACC = int(mujoco.mjtWarning.mjWARN_BADQACC)


class Scenes:
    """A block of scenes stepped in this process (see the module docstring)."""

    def __init__(self, cfg: EnvConfig, params: list[scene.SceneParams], arm=None):
        self.cfg = cfg
        self.arm = description.load(arm if arm is not None else "pa10")
        self.timing = control.timing(cfg)
        self.models = [compile_scene(cfg, p, self.arm) for p in params]
        self.datas = [mujoco.MjData(m) for m in self.models]
        _, self.info = _nominal(cfg.objects, self.arm.asset)
        self.index = self.info.arm
        self.geom_object = np.asarray(self.info.geom_object)
        self.unstable = np.zeros(len(params), bool)
        for m, d, p in zip(self.models, self.datas, params, strict=True):
            d.qpos[:] = np.asarray(p.qpos, float)
            self._place_arm(d, d.qpos[self.index.qpos].copy())
            mujoco.mj_forward(m, d)

    def __len__(self) -> int:
        return len(self.datas)

    def _place_arm(self, d, q):
        d.qpos[self.index.qpos] = q
        d.qvel[self.index.dof] = 0.0
        d.ctrl[: self.index.num_joints] = q

    # -- readings -----------------------------------------------------------------------------
    def frames(self):
        """Body positions (n, nbody, 3) and rotation matrices (n, nbody, 3, 3)."""
        xpos = np.stack([d.xpos for d in self.datas])
        return xpos, np.stack([d.xmat.reshape(-1, 3, 3) for d in self.datas])

    def cast(self, poses: np.ndarray, rays: np.ndarray):
        """Every pixel's ray from every camera pose (V, 4, 4); `rays` (P, 3) in the camera frame.

        Returns (dist (n, V, P) float32, -1 where nothing is hit; geom (n, V, P) int32)."""
        poses = np.asarray(poses, float)
        v, p = poses.shape[0], rays.shape[0]
        dist = np.empty((len(self), v, p), np.float32)
        geom = np.empty((len(self), v, p), np.int32)
        groups = np.asarray(camera.VISIBLE_GROUPS, np.uint8)
        g_buf, d_buf = np.zeros(p, np.int32), np.zeros(p, np.float64)
        for i, (m, d) in enumerate(zip(self.models, self.datas, strict=True)):
            for j in range(v):
                vec = (rays @ poses[j, :3, :3].T).reshape(-1)
                origin = poses[j, :3, 3].copy()
                mujoco.mj_multiRay(m, d, origin, vec, groups, 1, -1, g_buf, d_buf, None, p, 10.0)
                dist[i, j], geom[i, j] = np.where(g_buf >= 0, d_buf, -1.0), g_buf
        return dist, geom

    def state(self) -> np.ndarray:
        """(n, S) float64: every scene's full integration state (`mj_getState`)."""
        out = []
        for m, d in zip(self.models, self.datas, strict=True):
            s = np.empty(mujoco.mj_stateSize(m, STATE))
            mujoco.mj_getState(m, d, s, STATE)
            out.append(s)
        return np.stack(out)

    def restore(self, states: np.ndarray, unstable: np.ndarray) -> None:
        """Sets every scene to its row of `states` (from `state`) and its unstable flag."""
        for m, d, s in zip(self.models, self.datas, np.asarray(states, float), strict=True):
            mujoco.mj_setState(m, d, s, STATE)
            mujoco.mj_forward(m, d)
        self.unstable = np.asarray(unstable, bool).copy()

    # -- stepping -----------------------------------------------------------------------------
    def advance(self, i: int, ctrl) -> bool:
        """One physics step of scene `i` with the arm's joint targets `ctrl` (J,). False once the
        scene is unstable (module docstring): it then no longer steps."""
        if self.unstable[i]:
            return False
        d = self.datas[i]
        d.ctrl[: self.index.num_joints] = ctrl
        mujoco.mj_step(self.models[i], d)
        if not np.abs(d.qvel).max() <= self.cfg.max_speed or d.warning[_BAD_QACC].number:
            self.unstable[i] = True
            return False
        return True

    # -- a push -------------------------------------------------------------------------------
    def push(self, waypoints: np.ndarray) -> dict:
        """Executes one push per scene along its joint waypoints (n, W, J), as `env.PushEnv.step`:
        the arm placed at row 0, then descend, push, retract and settle under `control`.

        Returns the push's metrics, (n,) arrays: stopped, max_force, speed_ratio, unstable (so
        far), touched (n, objects + 1)."""
        cfg, tm, idx = self.cfg, self.timing, self.index
        way = np.asarray(waypoints, float)
        n = len(self)
        fa = idx.force_adr
        rod, qadr = idx.rod_geom, idx.qpos
        objects = self.info.num_objects + 1
        tare = np.zeros((n, 3))
        for i, (m, d) in enumerate(zip(self.models, self.datas, strict=True)):
            if not self.unstable[i]:
                self._place_arm(d, way[i, 0])
                mujoco.mj_forward(m, d)
            tare[i] = d.sensordata[fa : fa + 3]
        cs = control.initial_state(way, np)
        limits = np.asarray(idx.speed_limits, float)
        touched = np.zeros((n, objects), bool)
        ratio = np.zeros(n)
        q = np.stack([d.qpos[qadr] for d in self.datas])
        pushing_until = tm.descend + tm.push
        for t in range(tm.total):
            target, wanted, r = control.command(
                cfg=cfg, tm=tm, way=way, cs=cs, t=t, q=q, speed_limits=limits, xp=np
            )
            ratio = np.maximum(ratio, r)
            force = np.zeros(n)
            for i, d in enumerate(self.datas):
                if not self.advance(i, target[i]):
                    continue
                q[i] = d.qpos[qadr]
                f = d.sensordata[fa : fa + 3] - tare[i]
                force[i] = np.sqrt(f @ f)
                if t < pushing_until and d.ncon:
                    geoms = d.contact.geom
                    on_rod = ((geoms[:, 0] == rod) | (geoms[:, 1] == rod)) & (d.contact.dist < 0)
                    if on_rod.any():
                        hit = np.where(geoms[:, 0] == rod, geoms[:, 1], geoms[:, 0])[on_rod]
                        other = self.geom_object[hit]
                        touched[i, other[other >= 0]] = True
            cs = control.sense(
                cfg=cfg, tm=tm, way=way, cs=cs, t=t, target=target, wanted=wanted, force=force, xp=np
            )
        return {
            "stopped": cs.stopped.copy(),
            "max_force": cs.max_force.astype(np.float32),
            "speed_ratio": ratio.astype(np.float32),
            "unstable": self.unstable.copy(),
            "touched": touched,
        }


# ----------------------------------------------------------------------------------- the workers
def _serve(inbox, outbox) -> None:
    """A worker process (`python -m sims.physics.native FD_IN FD_OUT`): builds its block of scenes
    from the first message, then runs the `Scenes` calls it is sent, pickled over two pipes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops the workers

    def reply(status, value):
        pickle.dump((status, value), outbox, protocol=pickle.HIGHEST_PROTOCOL)
        outbox.flush()

    try:
        cfg, params = pickle.load(inbox)
        scenes = Scenes(cfg, params)
        reply("ok", len(scenes))
    except BaseException:  # noqa: BLE001 (reported to the parent, which raises it)
        reply("error", traceback.format_exc())
        return
    while True:
        try:
            name, args = pickle.load(inbox)
        except EOFError:
            return
        if name == "close":
            return
        try:
            reply("ok", getattr(scenes, name)(*args))
        except BaseException:  # noqa: BLE001
            reply("error", traceback.format_exc())


def _stop_workers(pipes, procs) -> None:
    """Asks every worker to stop, closes its pipes and waits for it (killed after 5 s)."""
    for out, _ in pipes:
        try:
            pickle.dump(("close", ()), out, protocol=pickle.HIGHEST_PROTOCOL)
            out.flush()
        except (BrokenPipeError, OSError, ValueError):
            pass
    for (out, inbox), proc in zip(pipes, procs, strict=True):
        for f in (out, inbox):
            try:
                f.close()
            except OSError:
                pass
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class World:
    """A batch of scenes over `workers` processes (1: in this process); the `Scenes` calls,
    batched along the scene axis in the order of `params`.

    Workers are plain subprocesses (`python -m sims.physics.native`), not `multiprocessing`
    children, so that a user's script needs no `if __name__ == "__main__"` guard."""

    def __init__(self, cfg: EnvConfig, params: scene.SceneParams, workers: int | None = None):
        rows = split_scenes(params)
        n = len(rows)
        workers = default_workers() if workers is None else int(workers)
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        workers = min(workers, n)
        self._local, self._pipes, self._procs = None, [], []
        self._stop = weakref.finalize(self, _stop_workers, self._pipes, self._procs)
        if workers == 1:
            self._local = Scenes(cfg, rows)
            return
        bounds = np.linspace(0, n, workers + 1).astype(int)
        self._blocks = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
        env["JAX_PLATFORMS"] = "cpu"  # a worker only imports JAX (through the scene module)
        try:
            for a, b in self._blocks:
                to_child, from_parent = os.pipe()[::-1]
                from_child, to_parent = os.pipe()
                proc = subprocess.Popen(
                    [sys.executable, "-m", "sims.physics.native", str(from_parent), str(to_parent)],
                    pass_fds=(from_parent, to_parent), env=env, stdout=subprocess.DEVNULL,
                )  # fmt: skip
                os.close(from_parent)
                os.close(to_parent)
                self._procs.append(proc)
                self._pipes.append((os.fdopen(to_child, "wb"), os.fdopen(from_child, "rb")))
                self._send(len(self._pipes) - 1, (cfg, rows[a:b]))
            self._gather()
        except BaseException:
            self.close()
            raise

    def _send(self, b, message):
        out = self._pipes[b][0]
        pickle.dump(message, out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()

    def _gather(self):
        out = []
        for (_, inbox), proc in zip(self._pipes, self._procs, strict=True):
            try:
                status, value = pickle.load(inbox)
            except EOFError:
                raise RuntimeError(
                    f"native physics worker {proc.pid} died (exit {proc.poll()})"
                ) from None
            if status != "ok":
                raise RuntimeError(f"native physics worker {proc.pid} failed:\n{value}")
            out.append(value)
        return out

    def _call(self, name, *per_block):
        """Calls `Scenes.name` on every block; `per_block[k]` holds the k-th argument per block."""
        for b in range(len(self._pipes)):
            self._send(b, (name, tuple(arg[b] for arg in per_block)))
        return self._gather()

    def _split(self, x):
        if self._local is not None:
            return [x]
        return [x[a:b] for a, b in self._blocks]

    def frames(self):
        """`Scenes.frames` of every scene: body positions (n, nbody, 3) and rotations (n, nbody, 3, 3)."""
        if self._local is not None:
            return self._local.frames()
        parts = self._call("frames")
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(2))

    def cast(self, poses, rays):
        """`Scenes.cast` of every scene: hit distances and geoms (n, V, P) of `rays` from `poses`."""
        if self._local is not None:
            return self._local.cast(poses, rays)
        every = [poses] * len(self._pipes), [rays] * len(self._pipes)
        parts = self._call("cast", *every)
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(2))

    def push(self, waypoints) -> dict:
        """`Scenes.push` of every scene along its waypoints (n, W, J); the metrics as (n, ...) arrays."""
        if self._local is not None:
            return self._local.push(waypoints)
        parts = self._call("push", self._split(np.asarray(waypoints)))
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def state(self) -> np.ndarray:
        """`Scenes.state` of every scene: (n, S) float64 integration states."""
        if self._local is not None:
            return self._local.state()
        return np.concatenate(self._call("state"))

    def restore(self, states, unstable) -> None:
        """`Scenes.restore`: every scene set to its row of `states` (n, S) and `unstable` (n,)."""
        if self._local is not None:
            return self._local.restore(states, unstable)
        self._call("restore", self._split(np.asarray(states)), self._split(np.asarray(unstable)))

    def close(self) -> None:
        """Stops the worker processes (killed after 5 s); the world is unusable after it. A world
        still open when the interpreter exits is closed then (``weakref.finalize``)."""
        self._stop()
        self._pipes, self._procs = [], []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ------------------------------------------------------------------------------ the study's loop
class Snapshot(NamedTuple):
    """The native engine's state of a scene in the loop's carry (`loop.Carry.state`).

    `physics` is the MuJoCo integration state (float64, NumPy: it never enters JAX, which would
    round it to float32); the JAX stages see the snapshot with `physics=None`."""

    params: scene.SceneParams
    xpos: jax.Array  # (nbody, 3)
    xmat: jax.Array  # (nbody, 3, 3)
    unstable: jax.Array  # () bool, in this trial so far
    physics: np.ndarray | None  # (S,) float64

    def frames(self):
        """World positions (nbody, 3) and rotation matrices (nbody, 3, 3) of every body (as
        `env.PushEnv.frames` of an MJX state)."""
        return self.xpos, self.xmat


class NativeEnv(PushSetup):
    """The push environment in CPU MuJoCo: `PushSetup` plus `workers` processes (None: every
    core). `sims.physics.batch.run_batches` runs it like `env.PushEnv`."""

    engine = "mujoco"

    def __init__(self, config: EnvConfig | None = None, workers: int | None = None):
        super().__init__(config)
        self.workers = default_workers() if workers is None else int(workers)
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")


# Scenes per vmapped block of the loop's stages. XLA's CPU runtime hangs for good (every thread
# parked, no CPU used) on a vmap over more than a few thousand of the IK solves that candidate
# pushes need: 200 scenes x 30 segments = 6,000 push plans hung in every one of six tries (with or
# without the multi-threaded Eigen pool, with or without async dispatch), 3,000 took 1.4 s, and the
# same 6,000 mapped in blocks of 1,000 took 3.2 s. So the stages vmap over blocks of scenes, one
# block after the other (`jax.lax.map`); a block's size does not depend on the workers.
SCENE_BLOCK = 32


def _over_scenes(fn):
    """`fn` of one scene, jitted over a batch of n scenes in blocks of at most `SCENE_BLOCK`
    (vmapped), all of one size: ceil(n / SCENE_BLOCK) blocks, the batch padded with copies of its
    last scene to fill them and the copies dropped after. (`jax.lax.map`'s `batch_size` would run a
    smaller last block, a second copy of the stage for XLA to compile: 200 scenes, 6 blocks of 32
    and one of 8, compiled each stage twice, tens of seconds of a study's start; docs/physics.md.)"""

    def over(*args):
        n = jax.tree.leaves(args)[0].shape[0]
        blocks = -(-n // SCENE_BLOCK)
        size = -(-n // blocks)

        def blocked(x):
            x = jnp.concatenate([x, jnp.repeat(x[-1:], blocks * size - n, axis=0)])
            return x.reshape((blocks, size) + x.shape[1:])

        out = jax.lax.map(lambda a: jax.vmap(fn)(*a), jax.tree.map(blocked, args))
        return jax.tree.map(lambda x: x.reshape((blocks * size,) + x.shape[2:])[:n], out)

    return jax.jit(over)


def _without_physics(carry):
    return carry._replace(state=carry.state._replace(physics=None))


class NativeLoop:
    """The study's batched `init(keys) -> carry`, `act(carry, informed) -> (carry, record)` and
    `error(carry)` on the native engine: `loop`'s stages jitted and vmapped over scenes, physics
    and ray casting in a `World` between them. Every call reads the world's state from the carry
    (and writes it back), so a carry restored from a checkpoint continues exactly."""

    def __init__(self, env: NativeEnv, cfg: loop.LoopConfig):
        loop.check_config(cfg)
        self.env, self.cfg = env, cfg
        self.poses = env.camera_poses(cfg.views, cfg.look_at)
        self._poses_np = np.asarray(self.poses, float)
        self.rays = camera.pixel_rays(cfg.camera)
        self._world, self._world_id = None, None
        # Where the time goes: seconds of each part, summed over the calls (JAX stages include
        # their compilation on first use).
        self.seconds = dict.fromkeys(("world", "choose", "plan", "physics", "cast", "learn", "state"), 0.0)
        info, geom_object, poses = env.info, env.info.geom_object, self.poses
        full = kinematics.full_precision

        def render(dist, geom, state):  # the native camera: the world's ray hits, as images
            return lambda key: camera.views_from_hits(
                dist=dist, geom=geom, geom_rgba=state.params.geom_rgba, key=key, geom_object=geom_object,
                config=cfg.camera,
            )  # fmt: skip

        def split(key):
            return tuple(jax.random.split(key, 4))

        def begin(state, dist, geom, k_obs, k_seg, k_loop):
            look = render(dist, geom, state)
            return loop.start(env, cfg, state, Snapshot.frames, look, poses, k_obs, k_seg, k_loop)[0]

        def after_push(carry, chosen, state, metrics, dist, geom):  # dist, geom None: no look
            look = render(dist, geom, state)
            return loop.after_push(cfg, carry, chosen, state, Snapshot.frames, metrics, look, poses)

        self._split = jax.jit(jax.vmap(split))
        self._randomize = jax.jit(jax.vmap(lambda k: scene.randomize(k, env.mj_model, info)))
        self._begin = _over_scenes(full(begin))
        self._choose = _over_scenes(full(lambda c, i: loop.choose(env, cfg, c, i)))
        self._plan = _over_scenes(full(lambda a: env.plan(a[:3], a[3:6]).waypoints))
        self._after_push = _over_scenes(full(after_push))
        self.error = jax.jit(jax.vmap(loop.error))

    # -- the world of a batch -------------------------------------------------------------------
    def _world_for(self, params) -> World:
        ident = hash((np.asarray(params.qpos).tobytes(), np.asarray(params.geom_size).tobytes()))
        if self._world is None or self._world_id != ident:
            self.close()
            self._world = World(self.env.config, jax.tree.map(np.asarray, params), self.env.workers)
            self._world_id = ident
        return self._world

    def close(self) -> None:
        """Closes the world of the last batch (its worker processes); the next call builds a new one."""
        if self._world is not None:
            self._world.close()
        self._world, self._world_id = None, None

    def _look(self, world):
        if not loop.needs_look_after(self.cfg):
            return None, None
        return world.cast(self._poses_np, self.rays)

    # -- the loop -------------------------------------------------------------------------------
    def init(self, keys) -> loop.Carry:
        """The first loop state of one trial per key `keys` (n,): scenes drawn, settled, seen and
        segmented; the world's float64 state in `carry.state.physics`."""
        k_scene, k_obs, k_seg, k_loop = self._split(keys)
        params = self._randomize(k_scene)
        # A new world, never the cached one: a chunk of the same scenes as the last (the random half
        # of a chunk of `batch` trials) would otherwise start where the last chunk's pushes left them.
        self.close()
        world = self._world_for(params)
        xpos, xmat = world.frames()
        dist, geom = world.cast(self._poses_np, self.rays)
        n = xpos.shape[0]
        state = Snapshot(
            params=params,
            xpos=jnp.asarray(xpos, jnp.float32),
            xmat=jnp.asarray(xmat, jnp.float32),
            unstable=jnp.zeros(n, bool),
            physics=None,
        )
        carry = self._begin(state, dist, geom, k_obs, k_seg, k_loop)
        return carry._replace(state=carry.state._replace(physics=world.state()))

    def _timed(self, part, fn, *args):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        self.seconds[part] += time.perf_counter() - t0
        return out

    def act(self, carry: loop.Carry, informed):
        """One action of every trial of `carry` (`informed` (n,) bool: the policy of each):
        `(carry, loop.Record)` after the push, the world restored from and written back to the carry."""
        world = self._timed("world", self._world_for, carry.state.params)
        self._timed("state", world.restore, carry.state.physics, np.asarray(carry.state.unstable))
        jc = _without_physics(carry)
        chosen = self._timed("choose", self._choose, jc, informed)
        waypoints = np.asarray(self._timed("plan", self._plan, chosen.action))
        metrics = self._timed("physics", world.push, waypoints)
        xpos, xmat = world.frames()
        dist, geom = self._timed("cast", self._look, world)
        state = Snapshot(
            params=jc.state.params,
            xpos=jnp.asarray(xpos, jnp.float32),
            xmat=jnp.asarray(xmat, jnp.float32),
            unstable=jnp.asarray(metrics["unstable"]),
            physics=None,
        )
        report = {k: jnp.asarray(metrics[k]) for k in ("stopped", "unstable", "max_force")}
        new, record = self._timed("learn", self._after_push, jc, chosen, state, report, dist, geom)
        physics = self._timed("state", world.state)
        return new._replace(state=new.state._replace(physics=physics)), record

    def template(self, keys):
        """The carry's structure, shapes and dtypes for `keys` (n,) without running anything
        (`jax.eval_shape`; the physics leaf as a NumPy array of zeros)."""
        n = keys.shape[0]
        params = jax.eval_shape(self._randomize, jax.eval_shape(self._split, keys)[0])
        v, p, nbody = self._poses_np.shape[0], self.rays.shape[0], self.env.mj_model.nbody
        like = jax.ShapeDtypeStruct
        state = Snapshot(
            params=params,
            xpos=like((n, nbody, 3), jnp.float32),
            xmat=like((n, nbody, 3, 3), jnp.float32),
            unstable=like((n,), bool),
            physics=None,
        )
        hits = like((n, v, p), jnp.float32), like((n, v, p), jnp.int32)
        split = jax.eval_shape(self._split, keys)
        carry = jax.eval_shape(self._begin, state, *hits, *split[1:])
        size = mujoco.mj_stateSize(_nominal(self.env.config.objects)[0], STATE)  # the same for every scene
        return carry._replace(state=carry.state._replace(physics=np.zeros((n, size))))


if __name__ == "__main__":  # a worker of `World`
    _serve(os.fdopen(int(sys.argv[1]), "rb"), os.fdopen(int(sys.argv[2]), "wb"))
