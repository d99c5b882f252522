"""The evaluation figures (the paper's Figures 9-11) and the rerun recording show the run's signals,
labelled with units and titled with controller, plant and scenario, and are written atomically."""
import numpy as np
import pytest

from agents.base import Controller
from bench.evaluate import evaluate


class ConstantDrive(Controller):
    """Drives actuator 1 with 3 V (beyond the 2 V limit) and the others with 0.5 V."""

    name = "constant"

    def reset(self, batch_size):
        self.b = batch_size

    def step(self, sensors_v, reference_v=None):
        return np.tile([3.0, 0.5, 0.5, 0.5], (self.b, 1))


@pytest.fixture(scope="module")
def ev_fir():
    return evaluate(ConstantDrive(), plant="fir", scenario="sim1", seconds=5.0, warmup=1.0)


@pytest.fixture
def captured(monkeypatch):
    """Keep the figures plot_evaluation saves, to inspect what they show."""
    import bench.plots as plots

    figs = {}
    real = plots._save

    def keep(fig, path):
        figs[path.name] = fig
        return real(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    import matplotlib.pyplot as plt

    monkeypatch.setattr(plt, "close", lambda fig=None: None)  # keep them open for inspection
    return figs


def test_three_png_figures_are_written_and_nothing_else(ev_fir, tmp_path):
    from bench.plots import plot_evaluation

    paths = plot_evaluation(ev_fir, tmp_path / "figs")
    assert [p.name for p in paths] == ["sensors_time.png", "sensors_psd.png", "actuator_drives.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 20_000
    assert sorted(x.name for x in (tmp_path / "figs").iterdir()) == sorted(p.name for p in paths), "no temp files left"


def test_figures_show_the_signals_with_units_titles_and_limits(ev_fir, tmp_path, captured):
    from bench.plots import plot_evaluation

    plot_evaluation(ev_fir, tmp_path)
    time_fig, psd_fig, drive_fig = (captured[n] for n in ("sensors_time.png", "sensors_psd.png", "actuator_drives.png"))
    for fig in (time_fig, psd_fig, drive_fig):
        title = fig._suptitle.get_text()
        assert "constant on fir" in title and "sim1" in title and "simulation" in title
        assert len(fig.axes) == 4
    # Figure 9: both runs, a window after the warm-up, volts
    ax = time_fig.axes[0]
    assert ax.get_ylabel() == "d1 (V)" and time_fig.axes[-1].get_xlabel() == "time (s)"
    unc_line, ctl_line = ax.get_lines()[:2]
    n0 = ev_fir.warmup_samples
    assert unc_line.get_xdata()[0] == pytest.approx(n0 / 1000.0)
    np.testing.assert_array_equal(ctl_line.get_ydata(), ev_fir.controlled.sensors[0, n0:n0 + len(ctl_line.get_ydata()), 0])
    assert not np.allclose(unc_line.get_ydata(), ctl_line.get_ydata())
    # Figure 10: 40-70 Hz, log scale, the three tones marked
    ax = psd_fig.axes[2]
    assert ax.get_yscale() == "log" and ax.get_xlim() == (40.0, 70.0) and "V$^2$/Hz" in ax.get_ylabel()
    marked = sorted({round(line.get_xdata()[0], 3) for line in ax.get_lines()[2:]})
    assert marked == [52.0, 55.0, 58.0]
    # Figure 11: the clipped drive sits on the +2 V limit line
    ax = drive_fig.axes[0]
    drive, *limits = ax.get_lines()
    assert {line.get_ydata()[0] for line in limits} == {2.0, -2.0}
    np.testing.assert_array_equal(drive.get_ydata(), 2.0)


def test_rig_figures_say_emulated_experiment(tmp_path, captured):
    from bench.plots import plot_evaluation

    ev = evaluate("none", plant="rig", scenario="sim1", seconds=2.0, warmup=0.5)
    plot_evaluation(ev, tmp_path)
    assert all("emulated experiment" in f._suptitle.get_text() for f in captured.values())


def test_rerun_recording_holds_the_same_signals(ev_fir, tmp_path):
    from rerun.chunk import RrdReader

    from bench.recording import record_evaluation

    path = record_evaluation(ev_fir, tmp_path / "run.rrd")
    assert [p.name for p in tmp_path.iterdir()] == ["run.rrd"], "written atomically, no temp file left"
    chunks = {c.entity_path: c for c in RrdReader(path).stream()}
    for entity in ("/row0/sensors/d1/uncontrolled", "/row0/sensors/d4/controlled", "/row0/drives/x1",
                   "/row0/drives/limit_pos", "/row0/exciter/x0", "/summary"):
        assert entity in chunks, entity

    def values(entity):
        col = chunks[entity].to_record_batch().column("Scalars:scalars")
        return np.asarray(col.flatten(), dtype=float)

    np.testing.assert_array_equal(values("/row0/sensors/d4/controlled"), ev_fir.controlled.sensors[0, :, 3])
    np.testing.assert_array_equal(values("/row0/drives/x1"), ev_fir.controlled.drives[0, :, 0])
    np.testing.assert_array_equal(values("/row0/exciter/x0"), ev_fir.uncontrolled.x0[0])
