"""Rigid-body plants: dm_control suite tasks and Gymnasium environments, recorded in the MCAP format of the reactor.

``run_campaign("dmc:cartpole-swingup", out, runs, steps, seed, policy)`` writes ``run-NNNNN.mcap`` per episode,
with the same campaign semantics as :func:`plants.reactor.campaign.run_campaign` (:mod:`plants.pool`: workers,
shards, atomic files, never replacing files without ``overwrite``). Episode ``i`` depends only on ``(seed, i)``: its
environment seed and its policy's generator come from ``SeedSequence(seed, spawn_key=(i,))``.

Sample ``k`` of an episode is dm_env's time step ``k`` (observation, and the reward and discount received on
arriving there; 0 and 1 at the first sample), the physics at that instant, and the action chosen there and held to
the next sample. An episode has ``steps`` samples (``steps - 1`` environment steps); the task's own time limit is
replaced by ``steps``, so it ends early only when the task terminates. Channels: docs/recording-format.md and
:func:`plants.mujoco.recording.channels`. The environments: :mod:`plants.mujoco.simulators`.

OpenGL: recording proprioception needs none; pixels need EGL or OSMesa (:mod:`plants.mujoco.opengl`, imported
first, sets ``MUJOCO_GL`` before dm_control is loaded).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from .opengl import configure_gl, pixel_backend  # first: MUJOCO_GL is set before anything can import dm_control
from plants.campaign_files import campaign_output
from plants.pool import check_stop, chunks, run_chunks, run_path, shard_indices
from plants.reactor.recording import versions as campaign_versions
from . import exploration
from .exploration import POLICIES, PolicyConfig
from .recording import expected_metadata, write_episode
from .simulators import PLANTS_DMC, PLANTS_GYM, EpisodeConfig, Plant, make_sim, parse_plant

__all__ = ["PLANTS_DMC", "PLANTS_GYM", "POLICIES", "EpisodeConfig", "Plant", "configure_gl", "make_sim", "parse_plant",
           "run_campaign"]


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
    acts = exploration.actions(cfg.policy, sim.action_space, cfg.steps, rng)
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
                        sim=None, progress=None, overwrite: bool = True) -> list[dict]:
    sim = sim or make_sim(plant, cfg)
    versions, summaries = campaign_versions("mujoco", "dm_control", "gymnasium", "mcap", "protobuf"), []
    for i in indices:
        check_stop()
        ep = simulate_episode(sim, i, seed)
        check_stop()
        write_episode(sim, ep, run_path(Path(out_dir), i), seed, runs, versions, overwrite=overwrite)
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
                 image_format: str = "png", resume: bool = False) -> list[dict]:
    """Simulate and record episodes ``shard_indices(runs, shard)`` of ``plant`` into ``out_dir/run-NNNNN.mcap``.

    policy: uniform, repeat (with ``repeat``) or ou (with ``theta``, ``sigma``). pixels: also record camera 0
    (``image_size`` square, png or jpeg) on /camera, dm_control plants only. Everything is checked before any file
    is written. Returns one summary per episode simulated (index, steps, return, terminated_early, ...), sorted by
    index. resume: keep the episodes of this campaign already in ``out_dir`` and simulate the missing ones
    (:mod:`plants.campaign_files`, which also holds the folder for the campaign).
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
    backend = pixel_backend() if pixels and p.family == "dmc" else None
    indices = shard_indices(int(runs), shard)
    made = []

    def checked_sim():  # built once, when the folder's files are checked or the first episode needs it
        if not made:
            made.append(_preflight(p, cfg, backend))
            exploration.check(cfg.policy, made[0].action_space, p.name)
        return made[0]

    campaign = {"plant": p.name, "seed": seed, "campaign_runs": runs, "steps": cfg.steps, "policy": policy,
                "policy_params": cfg.policy.params(), "pixels": cfg.pixels}
    with campaign_output(out_dir, indices, runs, campaign=campaign, overwrite=overwrite, resume=resume, shard=shard,
                         progress=progress,
                         expected=lambda i: expected_metadata(checked_sim(), i, episode_seeds(seed, i)[0], seed, runs)
                         ) as (out, todo):
        sim = checked_sim()
        if workers <= 1 or len(todo) <= 1:
            return _simulate_and_write(p.name, cfg, seed, runs, todo, str(out), sim, progress, overwrite)
        work = partial(_simulate_and_write, p.name, cfg, seed, runs, out_dir=str(out), overwrite=overwrite)
        return run_chunks(work, chunks(todo, workers, max_size=20), workers, progress)

