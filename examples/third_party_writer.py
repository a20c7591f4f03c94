"""Record a plant this project does not know, from docs/recording-format.md alone, and train a world model on it.

    python examples/third_party_writer.py [--out recordings/tank] [--runs 8] [--samples 400] [--train-steps 1000]

The plant is a gravity-drained water tank: inflow q through a valve that opens and closes at random, outflow
through an orifice at the bottom (Torricelli), A dh/dt = q - a sqrt(2 g h). Each run is written as a lab's own logger
would: with the plain ``mcap`` writer and ``protobuf`` messages whose schema is built here (no import from
``plants`` or ``worldmodel``; proto3 leaves out a closed valve's 0.0, as any protobuf writer does). Then the
script runs ``worldmodel info``, ``train`` (a small model, briefly) and ``evaluate`` on the files.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.writer import CompressionType, Writer

FORMAT_VERSION = "2.1"
SAMPLE_PERIOD_S = 2.0
AREA_M2, ORIFICE_M2, G = 0.5, 2e-3, 9.81
FIELD = descriptor_pb2.FieldDescriptorProto

# Each channel: topic, protobuf message, role, doc, and its fields (name, unit, protobuf field number, doc).
# The numbers are the .proto's own; field 1 of tank.Level was retired, so its fields start at 2.
CHANNELS = {
    "level": ("/tank/level", "tank.Level", "observation", "level gauge and outflow meter",
              [("level_m", "m", 2, "ultrasonic level gauge, sigma 5 mm"),
               ("outflow_L_per_s", "L/s", 3, "magnetic flow meter on the drain, sigma 0.05 L/s")]),
    "valve": ("/tank/valve", "tank.Valve", "action", "the inflow the valve lets in",
              [("inflow_L_per_s", "L/s", 1, "0 when closed")]),
    "state": ("/tank/state", "tank.State", "state", "the true level, for evaluation only",
              [("level_m", "m", 1, "")]),
}


def schema(message: str, fields) -> tuple[bytes, type]:
    """The schema record's data (a FileDescriptorSet of one proto3 file) and the message class."""
    package, _, name = message.rpartition(".")
    proto = descriptor_pb2.FileDescriptorProto(name=f"{package}/{name}.proto", package=package, syntax="proto3")
    msg = proto.message_type.add(name=name)
    for field_name, _, number, _ in fields:
        msg.field.add(name=field_name, number=number, type=FIELD.TYPE_DOUBLE, label=FIELD.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(proto)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(message))
    return descriptor_pb2.FileDescriptorSet(file=[proto]).SerializeToString(), cls


def simulate(samples: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One run: the valve's inflow (L/s) held over each sample period, the true level (m), and the readings."""
    inflow = np.where(rng.random(samples) < 0.5, 0.0, rng.uniform(1.0, 6.0, samples))
    hold = rng.integers(5, 30)  # the valve keeps its setting for a while
    inflow = np.repeat(inflow[::hold], hold)[:samples]
    level = np.empty(samples)
    h, sub = rng.uniform(0.2, 1.5), 20
    for k in range(samples):
        level[k] = h
        for _ in range(sub):  # explicit Euler, 20 substeps per sample
            h = max(h + SAMPLE_PERIOD_S / sub * (inflow[k] / 1e3 - ORIFICE_M2 * np.sqrt(2 * G * h)) / AREA_M2, 0.0)
    outflow = ORIFICE_M2 * np.sqrt(2 * G * level) * 1e3
    return {"inflow_L_per_s": inflow, "level_m": level,
            "level_read_m": level + rng.normal(0, 0.005, samples),
            "outflow_read_L_per_s": outflow + rng.normal(0, 0.05, samples)}


def write_run(path: Path, index: int, runs: int, samples: int, seed: int) -> None:
    """One run as one MCAP file, following docs/recording-format.md."""
    run = simulate(samples, np.random.default_rng([seed, index]))
    rows = {"level": [{"level_m": a, "outflow_L_per_s": b} for a, b in zip(run["level_read_m"],
                                                                           run["outflow_read_L_per_s"])],
            "valve": [{"inflow_L_per_s": q} for q in run["inflow_L_per_s"]],
            "state": [{"level_m": h} for h in run["level_m"]]}
    metadata = {  # every value JSON text; format_version is the one key the reader requires
        "format_version": FORMAT_VERSION, "plant": "tank", "run_index": index, "campaign_runs": runs, "seed": seed,
        "steps": samples, "sample_period_s": SAMPLE_PERIOD_S, "policy": "random valve",
        "observation_channels": ["/tank/level"], "action_channels": ["/tank/valve"], "state_channels": ["/tank/state"],
        "writer": "tank-logger 1.0"}
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="", library="tank-logger 1.0")
        writer.add_metadata("worldmodel", {k: json.dumps(v) for k, v in metadata.items()})
        for key, (topic, message, role, doc, fields) in CHANNELS.items():
            data, cls = schema(message, fields)
            schema_id = writer.register_schema(message, "protobuf", data)
            field_list = [{"name": n, "unit": u, "doc": d} for n, u, _, d in fields]  # scalars: no shape needed
            channel_id = writer.register_channel(topic, "protobuf", schema_id,
                                                 {"role": role, "doc": doc, "fields": json.dumps(field_list)})
            for k, values in enumerate(rows[key]):
                t_ns = round(k * SAMPLE_PERIOD_S * 1e9)
                writer.add_message(channel_id, t_ns, cls(**values).SerializeToString(), t_ns, k)
        writer.finish()
    tmp.replace(path)


def worldmodel(*argv) -> str:
    """``worldmodel ARGV...`` in a child process; prints and returns its output, ends the script if it fails."""
    argv = [str(a) for a in argv]
    print("$ worldmodel " + " ".join(argv), flush=True)
    res = subprocess.run([sys.executable, "-m", "worldmodel.cli", *argv], capture_output=True, text=True)
    print(res.stdout, end="")
    if res.returncode:
        print(res.stderr, end="", file=sys.stderr)
        sys.exit(res.returncode)
    return res.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("recordings/tank"))
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--samples", type=int, default=400, help="samples per run")
    ap.add_argument("--train-steps", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    data = a.out / "recordings"
    data.mkdir(parents=True, exist_ok=True)
    for i in range(a.runs):
        write_run(data / f"run-{i:05d}.mcap", i, a.runs, a.samples, a.seed)
    print(f"wrote {a.runs} runs of {a.samples} samples to {data}")
    worldmodel("info", data)
    seq = min(32, a.samples // 2)
    worldmodel("train", data, "--out", a.out / "model", "--steps", a.train_steps, "--seq", seq, "--batch", 8,
               "--warmup", min(50, a.train_steps), "--deter", 32, "--hidden", 32, "--stoch", 8, "--classes", 8,
               "--context", seq // 2, "--validation-fraction", 0.25, "--validate-every", a.train_steps,
               "--seed", a.seed, "--quiet")
    worldmodel("evaluate", a.out / "model", data, "--out", a.out / "report", "--context", seq // 2,
               "--horizon", min(20, a.samples - seq // 2), "--samples", 4, "--min-runs", 1, "--plot-runs", 1,
               "--overwrite", "--quiet")
    print(f"report: {a.out / 'report' / 'metrics.json'}")


if __name__ == "__main__":
    main()
