"""Rigid-body plants: dm_control suite tasks and Gymnasium environments, recorded in the MCAP format of the reactor.

``run_campaign("dmc:cartpole-swingup", out, runs, steps, seed, policy)`` writes ``run-NNNNN.mcap`` per episode,
with the same campaign semantics as :func:`plants.reactor.campaign.run_campaign` (:mod:`plants.pool`: workers,
shards, atomic files, never replacing files without ``overwrite``). Episode ``i`` depends only on ``(seed, i)``: its
environment seed and its policy's generator come from ``SeedSequence(seed, spawn_key=(i,))``.

Sample ``k`` of an episode is dm_env's time step ``k`` (observation, and the reward and discount received on
arriving there; 0 and 1 at the first sample), the physics at that instant, and the action chosen there and held to
the next sample. An episode has ``steps`` samples (``steps - 1`` environment steps); the task's own time limit is
replaced by ``steps``, so it ends early only when the task terminates. Channels: docs/recording-format.md and
:func:`channels`.

OpenGL: recording proprioception needs none. When ``MUJOCO_GL`` is unset this module sets it to ``disable`` at
import (no GLFW probing, no warnings), and :func:`configure_gl` switches it to ``egl`` or ``osmesa`` for pixels,
as long as neither dm_control nor mujoco has been imported yet (the backend is fixed at their import).
"""

from __future__ import annotations

import ctypes.util
import os
import sys
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

_USER_GL = os.environ.get("MUJOCO_GL")
if _USER_GL is None and "dm_control" not in sys.modules and "mujoco" not in sys.modules:
    os.environ["MUJOCO_GL"] = "disable"

from . import scene as mujoco_scene  # noqa: E402
from plants.pool import check_output, chunks, run_chunks, run_path, shard_indices  # noqa: E402
from plants.reactor.recording import versions as campaign_versions  # noqa: E402
from .exploration import POLICIES, ActionSpace, PolicyConfig  # noqa: E402
from .exploration import actions as policy_actions  # noqa: E402
from .exploration import check as check_policy  # noqa: E402
from .recording import write_episode  # noqa: E402

__all__ = ["PLANTS_DMC", "PLANTS_GYM", "POLICIES", "Plant", "configure_gl", "parse_plant", "run_campaign"]

PLANTS_DMC = ("cartpole-swingup", "pendulum-swingup", "reacher-easy", "cheetah-run", "walker-walk")
PLANTS_GYM = ("Pendulum-v1", "CartPole-v1", "Acrobot-v1", "MountainCar-v0", "MountainCarContinuous-v0")
DMC_BENCHMARKING = (
    "acrobot-swingup", "acrobot-swingup_sparse", "ball_in_cup-catch", "cartpole-balance", "cartpole-balance_sparse",
    "cartpole-swingup", "cartpole-swingup_sparse", "cheetah-run", "finger-spin", "finger-turn_easy",
    "finger-turn_hard", "fish-upright", "fish-swim", "hopper-stand", "hopper-hop", "humanoid-stand", "humanoid-walk",
    "humanoid-run", "manipulator-bring_ball", "pendulum-swingup", "point_mass-easy", "reacher-easy", "reacher-hard",
    "swimmer-swimmer6", "swimmer-swimmer15", "walker-stand", "walker-walk", "walker-run")
"""dm_control.suite.BENCHMARKING as DOMAIN-TASK (a test checks it against the installed dm_control), listed here
so that names are checked without importing dm_control, which would fix the OpenGL backend."""
NO_GL = "--pixels needs an OpenGL backend (EGL or OSMesa); none found: install libegl1 or libosmesa6"
_GL_OFF = ("disable", "disabled", "off", "false", "0")


@dataclass(frozen=True)
class Plant:
    """A parsed plant name: family 'dmc' (domain, task) or 'gym' (env_id)."""

    family: str
    domain: str = ""
    task: str = ""
    env_id: str = ""

    @property
    def name(self) -> str:
        return f"dmc:{self.domain}-{self.task}" if self.family == "dmc" else f"gym:{self.env_id}"


def _valid_names() -> str:
    return ", ".join([f"dmc:{p}" for p in PLANTS_DMC] + [f"gym:{p}" for p in PLANTS_GYM])


def parse_plant(name: str) -> Plant:
    """'dmc:DOMAIN-TASK' (any dm_control benchmarking task) or 'gym:ENV_ID' (a registered Gymnasium id); the
    prefix may be left out where the rest is unambiguous. Unknown names raise ValueError listing the valid ones."""
    family, _, rest = str(name).partition(":") if ":" in str(name) else ("", "", str(name))
    if family in ("dmc", "") and rest in DMC_BENCHMARKING:
        domain, task = rest.split("-", 1)
        return Plant("dmc", domain, task)
    if family in ("gym", "") and rest:
        import gymnasium

        if rest in gymnasium.registry and not rest.startswith("plants/"):
            return Plant("gym", env_id=rest)
    raise ValueError(f"unknown plant {name!r}; valid: {_valid_names()} (and dmc:DOMAIN-TASK for any "
                     f"dm_control benchmarking task, gym:ID for any registered Gymnasium id)")


# --- OpenGL --------------------------------------------------------------------------------------------------

def _sim_imported() -> bool:
    return "dm_control" in sys.modules or "mujoco" in sys.modules


def configure_gl(pixels: bool = False) -> str:
    """Choose MUJOCO_GL before dm_control / mujoco are imported; returns the value in force.

    The user's MUJOCO_GL is always kept. Otherwise: for pixels 'egl' if libEGL is found, else 'osmesa' if
    libOSMesa is, else 'disable'; without pixels 'disable'.
    """
    if _USER_GL is not None or _sim_imported():
        return os.environ.get("MUJOCO_GL", "")
    wanted = "disable"
    if pixels:
        wanted = ("egl" if ctypes.util.find_library("EGL") else
                  "osmesa" if ctypes.util.find_library("OSMesa") else "disable")
    os.environ["MUJOCO_GL"] = wanted
    return wanted


def _pixel_backend() -> str:
    """The backend for rendering, or RuntimeError (one line) when there is none."""
    backend = configure_gl(True).lower()
    if backend in _GL_OFF:
        if _USER_GL is not None:
            raise RuntimeError(f"--pixels needs an OpenGL backend (EGL or OSMesa); MUJOCO_GL={_USER_GL} turns "
                               f"rendering off: unset it or set MUJOCO_GL=egl")
        if (ctypes.util.find_library("EGL") or ctypes.util.find_library("OSMesa")) and _sim_imported():
            raise RuntimeError("--pixels: dm_control was already loaded without OpenGL in this process "
                               "(MUJOCO_GL=disable); record pixels from a fresh process or set MUJOCO_GL=egl first")
        raise RuntimeError(NO_GL)
    return backend


# --- one environment, reused for many episodes ----------------------------------------------------------------

@dataclass(frozen=True)
class EpisodeConfig:
    steps: int
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    pixels: bool = False
    image_size: int = 64
    image_format: str = "png"


class _DmcSim:
    """A dm_control suite environment and the per-sample copies of its observation and physics."""

    def __init__(self, plant: Plant, cfg: EpisodeConfig):
        configure_gl(cfg.pixels)
        from absl import logging as absl_logging
        from dm_control import suite

        self.plant, self.cfg = plant, cfg
        level = absl_logging.get_verbosity()
        absl_logging.set_verbosity(absl_logging.ERROR)  # model-compiler deprecation notes (cheetah) on every load
        try:
            self.env = suite.load(plant.domain, plant.task, task_kwargs={"random": 0, "time_limit": float("inf")})
        finally:
            absl_logging.set_verbosity(level)
        spec = self.env.action_spec()
        self.action_space = ActionSpace(tuple(spec.shape), tuple(np.broadcast_to(spec.minimum, spec.shape).tolist()),
                                        tuple(np.broadcast_to(spec.maximum, spec.shape).tolist()))
        self.dt = float(self.env.control_timestep())
        self.physics = self.env.physics
        self.model, self.data = self.physics.model.ptr, self.physics.data.ptr
        obs_spec = self.env.observation_spec()
        self.obs_shapes = {k: tuple(v.shape) or (1,) for k, v in obs_spec.items()}
        self.obs_scalars = {k: tuple(v.shape) == () for k, v in obs_spec.items()}
        self.bodies = mujoco_scene.body_names(self.model)
        m = self.model
        self.state_shapes = {"qpos": (m.nq,), "qvel": (m.nv,), **({"act": (m.na,)} if m.na else {})}

    def reset(self, seed: int) -> None:
        self.env.task.random.seed(seed)  # the same generator state as suite.load(..., task_kwargs={"random": seed})
        self._ts = self.env.reset()

    def step(self, action: np.ndarray) -> tuple[float, float, str | None]:
        ts = self._ts = self.env.step(action)
        end = None if not ts.last() else ("terminated" if ts.discount == 0 else "truncated")
        return float(ts.reward), float(ts.discount), end

    def buffers(self, n: int) -> dict[str, np.ndarray]:
        """Empty per-sample buffers for n samples; ``bind`` them before ``record``."""
        b = {f"obs/{k}": np.empty((n,) + s) for k, s in self.obs_shapes.items()}
        b.update({f"state/{k}": np.empty((n,) + s) for k, s in self.state_shapes.items()})
        nb = len(self.bodies) - 1
        b.update({"xpos": np.empty((n, nb, 3)), "xquat": np.empty((n, nb, 4)), "time": np.empty(n)})
        if self.cfg.pixels:
            b["frames"] = np.empty((n, self.cfg.image_size, self.cfg.image_size, 3), np.uint8)
        return b

    def bind(self, b: dict[str, np.ndarray]) -> None:
        """Pair the buffers with live views of MjData (after reset), so that a sample costs a few row copies."""
        d = self.data
        self._obs_rows = [(key, b[f"obs/{key}"]) for key in self.obs_shapes]
        self._rows = [(b[f"state/{k}"], getattr(d, k)) for k in self.state_shapes]
        self._rows += [(b["xpos"], d.xpos[1:]), (b["xquat"], d.xquat[1:])]
        self._time, self._frames = b["time"], b.get("frames")

    def record(self, k: int) -> None:
        obs = self._ts.observation
        for key, rows in self._obs_rows:
            rows[k] = obs[key]  # a scalar (walker height) fills its (1,) row
        for rows, live in self._rows:
            rows[k] = live
        self._time[k] = self.data.time
        if self._frames is not None:
            self._frames[k] = self.physics.render(self.cfg.image_size, self.cfg.image_size, camera_id=self.camera_id)

    @property
    def camera_id(self) -> int:
        return 0 if self.model.ncam else -1

    def camera(self) -> str:
        return (self.model.cam(0).name or "camera_0") if self.model.ncam else "free_camera"

    def describe(self) -> dict:
        m = self.model
        return {"domain": self.plant.domain, "task": self.plant.task,
                "model": {"nq": m.nq, "nv": m.nv, "na": m.na, "nu": m.nu, "nbody": m.nbody, "ngeom": m.ngeom,
                          "timestep_s": float(m.opt.timestep)},
                "joints": [m.jnt(j).name for j in range(m.njnt)], "bodies": self.bodies[1:]}


class _GymSim:
    """A Gymnasium environment; the hidden state is ``env.unwrapped.state`` where the env has one."""

    def __init__(self, plant: Plant, cfg: EpisodeConfig):
        import gymnasium
        from gymnasium import spaces

        if cfg.pixels:
            raise ValueError(f"--pixels records dm_control cameras; {plant.name} is a Gymnasium plant")
        self.plant, self.cfg = plant, cfg
        try:
            self.env = gymnasium.make(plant.env_id, max_episode_steps=max(cfg.steps, 1))
        except Exception as exc:  # noqa: BLE001 - missing extras (box2d, mujoco-py, ...)
            raise ValueError(f"{plant.name} cannot be made here: {type(exc).__name__}: {exc}") from None
        a, o = self.env.action_space, self.env.observation_space
        if isinstance(a, spaces.Discrete):
            self.action_space = ActionSpace((1,), n=int(a.n))
            self._native = lambda row: int(row[0]) + int(a.start)
        elif isinstance(a, spaces.Box):
            self.action_space = ActionSpace(tuple(a.shape), tuple(a.low.reshape(-1).tolist()),
                                            tuple(a.high.reshape(-1).tolist()), dtype=str(a.dtype))
            self._native = lambda row: row.astype(a.dtype).reshape(a.shape)
        else:
            raise ValueError(f"{plant.name}: action space {a} is neither Box nor Discrete")
        if isinstance(o, spaces.Box):
            shape, self.obs_dtype = tuple(o.shape), ("float32" if o.dtype == np.float32 else "float64")
        elif isinstance(o, spaces.Discrete):
            shape, self.obs_dtype = (1,), "float64"
        else:
            raise ValueError(f"{plant.name}: observation space {o} is neither Box nor Discrete")
        self.obs_shapes = {"observation": shape}
        u = self.env.unwrapped
        self.dt = float(getattr(u, "dt", None) or getattr(u, "tau", None) or 1.0)
        self.nominal_dt = not (getattr(u, "dt", None) or getattr(u, "tau", None))
        self.env.reset(seed=0)
        state = getattr(u, "state", None)
        self.state_shapes = {"state": (np.asarray(state, np.float64).size,)} if state is not None else {}
        self.bodies = ["world"]

    def reset(self, seed: int) -> None:
        self._obs, _ = self.env.reset(seed=seed)

    def step(self, action: np.ndarray) -> tuple[float, float, str | None]:
        self._obs, reward, terminated, truncated, _ = self.env.step(self._native(action))
        end = "terminated" if terminated else ("truncated" if truncated else None)
        return float(reward), 0.0 if terminated else 1.0, end

    def buffers(self, n: int) -> dict[str, np.ndarray]:
        b = {"obs/observation": np.empty((n,) + self.obs_shapes["observation"], self.obs_dtype), "time": np.empty(n)}
        b.update({f"state/{k}": np.empty((n,) + s) for k, s in self.state_shapes.items()})
        return b

    def bind(self, b: dict[str, np.ndarray]) -> None:
        self._b = b

    def record(self, k: int) -> None:
        b = self._b
        b["obs/observation"][k] = np.reshape(self._obs, self.obs_shapes["observation"])
        if self.state_shapes:
            b["state/state"][k] = np.asarray(self.env.unwrapped.state, np.float64).reshape(-1)
        b["time"][k] = k * self.dt

    def describe(self) -> dict:
        return {"env_id": self.plant.env_id, "state_source": "env.unwrapped.state" if self.state_shapes else None,
                "sample_period_nominal": self.nominal_dt}


def make_sim(plant: Plant | str, cfg: EpisodeConfig):
    plant = parse_plant(plant) if isinstance(plant, str) else plant
    return (_DmcSim if plant.family == "dmc" else _GymSim)(plant, cfg)


def episode_seeds(seed: int, index: int) -> tuple[int, np.random.Generator]:
    """(environment seed, policy generator) of episode ``index``: from SeedSequence(seed, spawn_key=(index,))."""
    env_ss, policy_ss = np.random.SeedSequence(seed, spawn_key=(index,)).spawn(2)
    return int(env_ss.generate_state(1)[0]), np.random.default_rng(policy_ss)


def _step(sim, action: np.ndarray) -> tuple[float, float, str | None]:
    """One environment step (a seam: tests replace it to inject a simulator failure)."""
    return sim.step(action)


@dataclass
class Episode:
    index: int
    env_seed: int
    steps: int
    actions: np.ndarray
    reward: np.ndarray
    discount: np.ndarray
    buffers: dict[str, np.ndarray]
    end: str | None = None


def simulate_episode(sim, index: int, seed: int) -> Episode:
    """Run episode ``index`` into numpy buffers (no file yet). A failing step raises RuntimeError."""
    cfg = sim.cfg
    env_seed, rng = episode_seeds(seed, index)
    acts = policy_actions(cfg.policy, sim.action_space, cfg.steps, rng)
    b = sim.buffers(cfg.steps)
    reward, discount = np.zeros(cfg.steps), np.ones(cfg.steps)
    sim.reset(env_seed)
    sim.bind(b)
    sim.record(0)
    n, end = cfg.steps, None
    for k in range(1, cfg.steps):
        try:
            reward[k], discount[k], end = _step(sim, acts[k - 1])
        except Exception as exc:  # noqa: BLE001 - any failure inside the simulator
            raise RuntimeError(f"episode {index}: simulator failed at step {k}: {type(exc).__name__}: "
                               f"{str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": ")) from exc
        sim.record(k)
        if end:
            n = k + 1
            break
    return Episode(index, env_seed, n, acts[:n], reward[:n], discount[:n], {k: v[:n] for k, v in b.items()}, end)


def _simulate_and_write(plant: str, cfg: EpisodeConfig, seed: int, runs: int, indices: list[int], out_dir: str,
                        sim=None, progress=None) -> list[dict]:
    sim = sim or make_sim(plant, cfg)
    versions, summaries = campaign_versions("mujoco", "dm_control", "gymnasium", "mcap", "protobuf"), []
    for i in indices:
        ep = simulate_episode(sim, i, seed)
        write_episode(sim, ep, run_path(Path(out_dir), i), seed, runs, versions)
        summaries.append({"index": i, "steps": ep.steps, "return": float(ep.reward.sum()),
                          "terminated_early": ep.end is not None, "termination": ep.end, "policy": cfg.policy.name})
        if progress:
            progress(1)
    return summaries


def _preflight(plant: Plant, cfg: EpisodeConfig, backend: str | None):
    """Build the environment once in this process (and render a frame for pixels) before any file is written."""
    if backend is None:
        return make_sim(plant, cfg)
    try:
        sim = make_sim(plant, cfg)
        sim.physics.render(8, 8, camera_id=sim.camera_id)
        return sim
    except ValueError:
        raise
    except ImportError as exc:
        raise RuntimeError(f"--pixels: the OpenGL backend MUJOCO_GL={backend} does not load ({exc}); "
                           f"install libegl1 or libosmesa6") from None
    except Exception as exc:  # noqa: BLE001 - no context, no device, ...
        raise RuntimeError(f"--pixels: rendering with MUJOCO_GL={backend} failed ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0] if str(exc) else ''}); install libegl1 or libosmesa6") from None


def run_campaign(plant: str, out_dir, runs: int, steps: int, seed: int, policy: str = "uniform", workers: int = 1,
                 shard=(0, 1), overwrite: bool = False, progress=None, pixels: bool = False, *, repeat: int = 4,
                 theta: float = 0.15, sigma: float = 0.3, image_size: int = 64,
                 image_format: str = "png") -> list[dict]:
    """Simulate and record episodes ``shard_indices(runs, shard)`` of ``plant`` into ``out_dir/run-NNNNN.mcap``.

    policy: uniform, repeat (with ``repeat``) or ou (with ``theta``, ``sigma``). pixels: also record camera 0
    (``image_size`` square, png or jpeg) on /camera, dm_control plants only. Everything is checked before any file
    is written. Returns one summary per episode (index, steps, return, terminated_early, ...), sorted by index.
    """
    p = parse_plant(plant)
    if int(steps) != steps or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps}")
    if int(runs) != runs or runs < 0:
        raise ValueError(f"runs must be an integer >= 0, got {runs}")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed}")
    if image_format not in ("png", "jpeg") or not 8 <= image_size <= 480:
        raise ValueError(f"images are png or jpeg, 8 to 480 pixels square; got {image_format} {image_size}")
    cfg = EpisodeConfig(int(steps), PolicyConfig(policy, repeat, theta, sigma), bool(pixels), int(image_size),
                        image_format)
    backend = _pixel_backend() if pixels and p.family == "dmc" else None
    indices = shard_indices(int(runs), shard)
    out = check_output(out_dir, indices, overwrite)
    sim = _preflight(p, cfg, backend)
    check_policy(cfg.policy, sim.action_space, p.name)
    out.mkdir(parents=True, exist_ok=True)
    if workers <= 1 or len(indices) <= 1:
        return _simulate_and_write(p.name, cfg, seed, runs, indices, str(out), sim, progress)
    work = partial(_simulate_and_write, p.name, cfg, seed, runs, out_dir=str(out))
    return run_chunks(work, chunks(indices, workers, max_size=20), workers, progress)

