"""Channels and file writing of the rigid-body plants (plants.mujoco.plants); byte layout by plants.recording.

Numeric channels (decoded column-wise by ``plants.recording.read``), one message per sample unless said:

- ``/obs`` (``dmc.Observation`` / ``gym.Observation``, role observation): dm_control, one field per observation
  key with its own name and shape (scalars as shape (1,)); gym, one field ``observation``.
- ``/action`` (``*.Action``, action): ``action`` (n,) float64; a Discrete space's index as a float, shape (1,).
- ``/reward`` (``*.Reward``, reward): ``reward`` and ``discount`` received on arriving at the sample (0 and 1 at
  the first).
- ``/physics`` (``dmc.Physics``, state): ``qpos``, ``qvel``, ``act`` (if na > 0), ``time``, and the body poses
  ``xpos`` (nbody-1, 3), ``xquat`` (nbody-1, 4) as (w, x, y, z); gym (``gym.State``): ``state``.
- ``/geometry`` (``mujoco.Geometry``, static): one message at the first sample, geom and body tables; the JSON
  list ``geoms`` in the channel metadata.

Foxglove channels (for viewers): ``/tf`` (``foxglove.FrameTransforms``, every body but the world, parent ``world``),
``/scene`` (``foxglove.SceneUpdate`` once), ``/camera`` (``foxglove.CompressedImage``, with pixels), ``/log``;
ground-truth events on ``/events`` (``worldmodel.Event``: kind ``termination``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from plants import __version__
from . import scene
from plants.recording import ChannelSpec, FieldSpec, RecordingWriter, foxglove

RESTORE = ("physics.data.qpos[:] = qpos; physics.data.qvel[:] = qvel; physics.data.act[:] = act (if any); "
           "physics.data.time = time; physics.forward()")


def _events_spec() -> ChannelSpec:
    return ChannelSpec("/events", "worldmodel.Event", "event", (
        FieldSpec("kind", dtype="string", doc="'termination'"),
        FieldSpec("name", dtype="string", doc="'terminated' (the task ended: discount 0) or 'truncated'"),
        FieldSpec("magnitude", doc="the sample index of the last sample"),
        FieldSpec("unit", dtype="string", doc="unit of magnitude"),
        FieldSpec("target", dtype="string", doc="unused")),
        doc="ground truth events: the episode's termination, if it ended before its steps")


def channels(sim) -> dict[str, ChannelSpec]:
    """The numeric channels of one plant instance (key -> spec); /geometry reflects the model's current state."""
    fam, space = sim.plant.family, sim.action_space
    if fam == "dmc":
        obs = tuple(FieldSpec(k, "", s, doc=f"dm_control observation {k!r}"
                              + (" (a scalar, stored with shape (1,))" if sim.obs_scalars[k] else ""))
                    for k, s in sim.obs_shapes.items())
    else:
        obs = (FieldSpec("observation", "", sim.obs_shapes["observation"], sim.obs_dtype,
                         doc=f"observation of {sim.plant.env_id}"),)
    if space.discrete:
        adoc = f"index of the discrete action, 0..{space.n - 1}, stored as a float of shape (1,)"
        bounds = (("action_minimum", json.dumps([0])), ("action_maximum", json.dumps([space.n - 1])),
                  ("action_n", json.dumps(space.n)))
    else:
        adoc = "action given to the environment, held from this sample to the next"
        bounds = (("action_minimum", json.dumps(list(space.minimum))),
                  ("action_maximum", json.dumps(list(space.maximum))))
    out = {
        "obs": ChannelSpec("/obs", f"{fam}.Observation", "observation", obs, doc="the environment's observation"),
        "action": ChannelSpec("/action", f"{fam}.Action", "action",
                              (FieldSpec("action", "", (space.size,), doc=adoc),),
                              doc=f"policy action ({space.describe()})", extra=bounds),
        "reward": ChannelSpec("/reward", f"{fam}.Reward", "reward", (
            FieldSpec("reward", "1", doc="reward received on arriving at this sample (earned by the previous "
                                         "action); 0 at the first sample"),
            FieldSpec("discount", "1", doc="discount on arriving here: 0 where the task terminated, else 1")),
            doc="the task's reward signal (dm_env time step semantics)"),
    }
    if fam == "dmc":
        m = sim.model
        fields = [FieldSpec("qpos", "", (m.nq,), doc="generalized positions (m for slide joints, rad for hinges, "
                                                     "position + unit quaternion for free/ball joints)"),
                  FieldSpec("qvel", "", (m.nv,), doc="generalized velocities (m/s, rad/s)")]
        if m.na:
            fields.append(FieldSpec("act", "", (m.na,), doc="actuator activations"))
        nb = len(sim.bodies) - 1
        fields += [FieldSpec("time", "s", doc="physics.data.time"),
                   FieldSpec("xpos", "m", (nb, 3), doc="derived from qpos: origin of every body but the world, in "
                                                      "the world frame (the same as /tf)"),
                   FieldSpec("xquat", "1", (nb, 4), doc="derived from qpos: orientation of every body but the "
                                                       "world, unit quaternion (w, x, y, z)")]
        out["physics"] = ChannelSpec("/physics", "dmc.Physics", "state", tuple(fields),
                                     doc="the full MuJoCo state (restore with " + RESTORE + ") and the body poses",
                                     extra=(("joints", json.dumps(sim.describe()["joints"])),
                                            ("bodies", json.dumps(sim.bodies[1:]))))
        geoms, _ = scene.geometry(m)
        out["geometry"] = ChannelSpec("/geometry", "mujoco.Geometry", "static", (
            FieldSpec("geom_body", "", (m.ngeom,), doc="body id of each geom (index into 'bodies')"),
            FieldSpec("geom_type", "", (m.ngeom,), doc="mjtGeom type (index into 'geom_types')"),
            FieldSpec("geom_size", "m", (m.ngeom, 3), doc="MuJoCo geom_size (half-sizes, radius, half-length)"),
            FieldSpec("geom_pos", "m", (m.ngeom, 3), doc="geom position in its body frame"),
            FieldSpec("geom_quat", "1", (m.ngeom, 4), doc="geom orientation in its body frame (w, x, y, z)"),
            FieldSpec("geom_rgba", "1", (m.ngeom, 4), doc="colour drawn (material colour where the geom has one)"),
            FieldSpec("body_parent", "", (m.nbody,), doc="parent body id of each body")),
            doc="static geometry, once at the first sample: enough to draw the scene without the model file",
            extra=(("geoms", json.dumps(geoms)), ("bodies", json.dumps(sim.bodies)),
                   ("geom_types", json.dumps(scene.GEOM_TYPES))))
    elif sim.state_shapes:
        out["physics"] = ChannelSpec("/physics", "gym.State", "state", (
            FieldSpec("state", "", sim.state_shapes["state"], doc="env.unwrapped.state after reset / each step"),),
            doc="the environment's internal state (classic control: no bodies)")
    out["events"] = _events_spec()
    return out


EPISODE_KEYS = ("steps", "terminated_early", "termination")
"""Metadata only simulating the episode tells."""


def expected_metadata(sim, index: int, env_seed: int, seed: int, runs: int) -> dict:
    """The metadata episode ``index`` (environment seed ``env_seed``) of the campaign gets, less ``EPISODE_KEYS``
    and its provenance (the versions)."""
    from types import SimpleNamespace

    meta = metadata(sim, SimpleNamespace(index=index, env_seed=env_seed, steps=0, end=None), channels(sim), seed,
                    runs, {})
    return {k: v for k, v in meta.items() if k not in EPISODE_KEYS + ("versions",)}


def metadata(sim, ep, chans, seed: int, runs: int, versions: dict) -> dict:
    cfg, fam = sim.cfg, sim.plant.family
    topics = {role: [c.topic for c in chans.values() if c.role == role]
              for role in ("observation", "action", "state", "reward", "static")}
    return {
        "plant": sim.plant.name, "family": fam, **sim.describe(),
        "run_index": ep.index, "campaign_runs": runs, "seed": seed, "episode_seed": ep.env_seed,
        "seeding": "SeedSequence(seed, spawn_key=(run_index,)).spawn(2) -> [environment seed (episode_seed), "
                   "policy generator]",
        "steps": ep.steps, "steps_requested": cfg.steps, "sample_period_s": sim.dt,
        "time_limit": "none: an episode runs steps samples unless the task terminates",
        "policy": cfg.policy.name, "policy_params": cfg.policy.params(),
        "action_space": sim.action_space.as_dict(),
        "observations": {k: list(s) for k, s in sim.obs_shapes.items()},
        "observation_channels": topics["observation"], "action_channels": topics["action"],
        "state_channels": topics["state"], "reward_channels": topics["reward"],
        "static_channels": topics["static"] + (["/scene"] if fam == "dmc" else []),
        "transform_channels": ["/tf"] if fam == "dmc" else [],
        "image_channels": ["/camera"] if cfg.pixels else [],
        "pixels": ({"camera": sim.camera(), "camera_id": sim.camera_id, "width": cfg.image_size,
                    "height": cfg.image_size, "format": cfg.image_format} if cfg.pixels else None),
        "terminated_early": ep.end is not None,
        "termination": None if ep.end is None else {"reason": ep.end, "sample": ep.steps - 1},
        "versions": versions, "writer": f"plants {__version__}",
    }


def write_episode(sim, ep, path: Path, seed: int, runs: int, versions: dict, overwrite: bool = True) -> None:
    """Record one simulated episode to ``path`` (atomically: a whole file or none). overwrite False:
    FileExistsError rather than replace a file at ``path`` (one that appeared meanwhile too)."""
    from foxglove_schemas_protobuf.Log_pb2 import Log

    chans = channels(sim)
    b, fam = ep.buffers, sim.plant.family
    t_ns = np.round(b["time"] * 1e9).astype(np.int64)
    t0 = int(t_ns[0])
    with RecordingWriter(path, metadata(sim, ep, chans, seed, runs, versions), library=f"plants {__version__}",
                         overwrite=overwrite) as w:
        if fam == "dmc":
            from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
            from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

            geoms, columns = scene.geometry(sim.model)
            w.write_columns(chans["geometry"], t_ns[:1], {k: v[None] for k, v in columns.items()})
            w.foreign_channel("/scene", SceneUpdate, "static", doc="one entity per body with its geoms' primitives")
            w.write_message("/scene", t0, scene.scene_update(geoms, sim.bodies, t0))
        w.write_columns(chans["obs"], t_ns, {f.name: b[f"obs/{f.name}"] for f in chans["obs"].fields})
        w.write_columns(chans["action"], t_ns, {"action": ep.actions})
        w.write_columns(chans["reward"], t_ns, {"reward": ep.reward, "discount": ep.discount})
        if "physics" in chans:
            w.write_columns(chans["physics"], t_ns, {f.name: b[f.name] if f.name in b else b[f"state/{f.name}"]
                                                     for f in chans["physics"].fields})
        if fam == "dmc":
            w.foreign_channel("/tf", FrameTransforms, "state", doc="body poses: parent 'world', child = body name")
            w.write_encoded("/tf", t_ns, foxglove.frame_transforms(t_ns, sim.bodies[1:], b["xpos"], b["xquat"]))
        if sim.cfg.pixels:
            from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

            w.foreign_channel("/camera", CompressedImage, "observation", doc=f"camera {sim.camera()} frames")
            for t, frame in zip(t_ns.tolist(), b["frames"]):
                img = CompressedImage(frame_id=sim.camera(), format=sim.cfg.image_format,
                                      data=scene.encode_image(frame, sim.cfg.image_format))
                img.timestamp.FromNanoseconds(t)
                w.write_message("/camera", t, img)
        events = chans["events"]
        w.channel(events)
        w.foreign_channel("/log", Log, "log", doc="the events as human-readable lines (Foxglove Log panel)")
        if ep.end is not None:
            t = int(t_ns[-1])
            w.write_message(events, t, events.message_class(kind="termination", name=ep.end,
                                                            magnitude=float(ep.steps - 1), unit="sample", target=""))
            log = Log(level=Log.INFO, name=sim.plant.name, message=f"termination: {ep.end} at sample {ep.steps - 1}")
            log.timestamp.FromNanoseconds(t)
            w.write_message("/log", t, log)
