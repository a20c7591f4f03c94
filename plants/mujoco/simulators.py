"""The rigid-body plants' simulators: dm_control suite tasks and Gymnasium environments behind one interface.

A plant is named ``dmc:DOMAIN-TASK`` or ``gym:ENV_ID`` (:func:`parse_plant`). :func:`make_sim` builds its
environment once, to be reused for many episodes: ``reset(seed)``, ``step(action) -> (reward, discount, end)``,
per-sample ``buffers(n)`` that ``bind`` pairs with the live simulator state and ``record(k)`` fills, and
``describe()`` for a recording's metadata. dm_control's task time limit is replaced by the episode's ``steps``;
Gymnasium's ``max_episode_steps`` is ``steps``. dm_control is imported only when a dm_control simulator is made,
after :mod:`plants.mujoco.opengl` has chosen ``MUJOCO_GL``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .opengl import configure_gl  # first: MUJOCO_GL is set before anything can import dm_control
from . import scene
from .exploration import ActionSpace, PolicyConfig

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


@dataclass(frozen=True)
class EpisodeConfig:
    """What every episode of a campaign shares: ``steps`` samples, the exploration policy, and with ``pixels``
    camera frames of ``image_size`` x ``image_size`` pixels encoded as ``image_format`` (png or jpeg)."""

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
        self.bodies = scene.body_names(self.model)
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
