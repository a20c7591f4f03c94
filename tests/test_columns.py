"""The column value object and the sample clock: made from real recordings (reactor, MuJoCo, a foreign layout),
their slices against the channels' own arrays, the label schemes, and the round trip through a checkpoint."""

import numpy as np
import pytest

from plants.mujoco import plants as mujoco_plants
from plants.reactor import campaign, simulate
from plants.recording import ChannelSpec, Column, Columns, FieldSpec, RecordingWriter, read
from plants.recording.columns import group_name

from worldmodel.config import DataConfig
from worldmodel import checkpoint
from worldmodel.data import loader as data


@pytest.fixture(scope="module")
def reactor(tmp_path_factory):
    out = tmp_path_factory.mktemp("reactor")
    campaign.run_campaign(simulate.ReactorCampaign(steps=12), out, runs=3, seed=5)
    return out


@pytest.fixture(scope="module")
def walker(tmp_path_factory):
    out = tmp_path_factory.mktemp("walker")
    mujoco_plants.run_campaign("dmc:walker-walk", out, runs=1, steps=6, seed=2)
    return read(out / "run-00000.mcap")


def check_slices(rec, columns: Columns) -> None:
    """Each field's slice of the channels' matrices side by side holds that field's values, flattened."""
    obs = np.concatenate([rec.channel(t).matrix() for t in columns.topics], 1)
    assert obs.shape[1] == columns.width == len(columns.labels()) == len(columns.dimensions())
    for c in columns:
        values = rec.channel(c.topic).data[c.field]
        np.testing.assert_array_equal(obs[:, columns.slices[c.key]], values.reshape(len(values), -1))
    for topic, span in columns.groups.items():
        np.testing.assert_array_equal(obs[:, span], rec.channel(topic).matrix())


def test_reactor_columns_labels_and_clock(reactor):
    rec = read(reactor / "run-00000.mcap")
    cols = Columns.of_recording(rec, ["/cstr/sensors", "/cstr/spectrum"])
    n_wl = rec.channel("/cstr/spectrum").data["absorbance"].shape[1]
    assert [c.key for c in cols][:2] == [("/cstr/sensors", "T_K"), ("/cstr/sensors", "Tj_K")]
    assert cols.units[("/cstr/sensors", "T_K")] == "K" and cols.units[("/cstr/sensors", "P_kPa")] == "kPa"
    assert cols.groups == {"/cstr/sensors": slice(0, 5), "/cstr/spectrum": slice(5, 5 + n_wl)}
    check_slices(rec, cols)
    labels = cols.labels()
    assert labels[:2] == ["/cstr/sensors.T_K", "/cstr/sensors.Tj_K"]
    assert labels[5] == "/cstr/spectrum.absorbance[0]" and labels[-1] == f"/cstr/spectrum.absorbance[{n_wl - 1}]"
    assert cols.fields()[0] == ("/cstr/sensors/T_K", slice(0, 1))
    assert cols.fields()[-1] == ("/cstr/spectrum/absorbance", slice(5, 5 + n_wl))
    assert cols.dimensions()[0] == (cols.columns[0], None) and cols.dimensions()[-1] == (cols.columns[-1], n_wl - 1)
    assert group_name("/cstr/spectrum") == "cstr_spectrum" and group_name("/") == "obs"
    # the clock: 0.1 min from the campaign's metadata, and the stamps agree with it
    assert rec.sample_period_s == 6.0
    assert np.diff(rec.channel("/cstr/sensors").t_ns).tolist() == [6_000_000_000] * 11


def test_mujoco_columns_with_array_fields(walker):
    """/physics holds (nbody - 1, 3) positions and (nbody - 1, 4) quaternions: each takes its product of columns."""
    cols = Columns.of_recording(walker, ["/obs", "/physics"])
    nb = walker.metadata["model"]["nbody"] - 1
    sizes = {c.key: c.size for c in cols}
    assert sizes[("/physics", "xpos")] == 3 * nb and sizes[("/physics", "xquat")] == 4 * nb
    assert sizes[("/obs", "height")] == 1
    check_slices(walker, cols)
    xpos = cols.slices[("/physics", "xpos")]
    assert cols.labels()[xpos.start + 4] == "/physics.xpos[4]"
    np.testing.assert_array_equal(np.concatenate([walker.channel(t).matrix() for t in cols.topics], 1)[:, xpos],
                                  walker.channel("/physics").data["xpos"].reshape(len(walker.channel("/obs")), -1))
    assert walker.sample_period_s == walker.metadata["sample_period_s"]
    assert walker.sample_period_s == pytest.approx(np.median(np.diff(walker.channel("/obs").t_ns)) / 1e9, rel=1e-6)


def test_foreign_layout_with_a_two_dimensional_field(tmp_path):
    """A channel of another layout: a scalar, a (2, 3) matrix and a vector; no sample period in its metadata, so
    the period comes from the stamps."""
    spec = ChannelSpec("/lab/probe", "lab.Probe", "observation",
                       (FieldSpec("p", "bar"), FieldSpec("grid", "K", (2, 3)), FieldSpec("v", "m/s", (2,))))
    t_ns = np.arange(5, dtype=np.int64) * 250_000_000
    rng = np.random.default_rng(0)
    values = {"p": rng.normal(size=5), "grid": rng.normal(size=(5, 2, 3)), "v": rng.normal(size=(5, 2))}
    with RecordingWriter(tmp_path / "probe.mcap", {"plant": "lab"}) as w:
        w.write_columns(spec, t_ns, values)
    rec = read(tmp_path / "probe.mcap")
    cols = Columns.of_recording(rec, ["/lab/probe"])
    assert cols.slices == {("/lab/probe", "p"): slice(0, 1), ("/lab/probe", "grid"): slice(1, 7),
                           ("/lab/probe", "v"): slice(7, 9)}
    check_slices(rec, cols)
    assert cols.labels() == ["/lab/probe.p", *(f"/lab/probe.grid[{k}]" for k in range(6)), "/lab/probe.v[0]",
                             "/lab/probe.v[1]"]
    obs = rec.channel("/lab/probe").matrix()
    np.testing.assert_array_equal(obs[:, cols.slices[("/lab/probe", "grid")]][:, 4], values["grid"][:, 1, 1])
    assert rec.sample_period_s == 0.25


def test_dataset_carries_columns_and_clock_through_a_checkpoint(reactor, tmp_path):
    ds = data.load(reactor, DataConfig(), seq=8, cache=False)
    rec = read(reactor / "run-00000.mcap")
    assert ds.columns == Columns.of_recording(rec, ["/cstr/sensors", "/cstr/spectrum"])
    n_wl = rec.channel("/cstr/spectrum").data["absorbance"].shape[1]
    assert ds.spec.obs_groups == (("cstr_sensors", 5), ("cstr_spectrum", n_wl))
    for ep in ds.train + ds.val:
        assert ep.sample_period_s == 6.0 and ep.t_ns.dtype == np.int64 and len(ep.t_ns) == len(ep)
        np.testing.assert_array_equal(ep.t_ns, read(ep.name).channel("/cstr/sensors").t_ns)
    # the stored form is the one checkpoints have always held: [[topic, field, size], ...], no units
    stored = ds.describe()["columns"]
    assert stored[0] == ["/cstr/sensors", "T_K", 1] and stored[-1][:2] == ["/cstr/spectrum", "absorbance"]
    checkpoint.save(tmp_path / "c.pt", {"data": ds.describe()})
    back = Columns.of(checkpoint.load(tmp_path / "c.pt")["data"]["columns"])
    assert back == ds.columns and back.stored() == stored
    assert back.units[("/cstr/sensors", "T_K")] == "" and ds.columns.units[("/cstr/sensors", "T_K")] == "K"
    assert Columns.of([tuple(c) for c in stored]) == back and Columns.of(back) is back
    assert Columns.of(stored[:1]) != back
    assert Columns.of([("/a", "x", 2, "K")]).columns == (Column("/a", "x", 2, "K"),)
