"""Every file the package writes explains itself: units, column names, the frame.

One small file of each kind is written through the command line (orbit, optimum, branch,
runs with and without a filter, sweeps of runs and a stability chart with traces, a
consistency check), and every dataset in it is walked.
"""

from __future__ import annotations

import h5py
import pytest

from tests.conftest import PROBLEMS
from tetherocp.cli import main
from tetherocp.h5attrs import FRAME

RUNS_SWEEP = f"""
name = "described"
scenario = "{PROBLEMS / 'estimate_dumbbell_fig6.toml'}"
backend = "vm"
traces = true
[overrides]
"run.orbits" = 0.01
[axes]
"sensors.tension_std_N" = [1.0, 2.0]
"""

CHART = f"""
name = "described_chart"
kind = "stability"
problem = "{PROBLEMS / 'dumbbell_i45_eps1.5.toml'}"
nodes = 20
traces = true
[axes]
"orbit.inclination_deg" = [10.0, 20.0]
"current.mean_eps" = [0.0, 0.5]
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("described")
    (d / "runs.toml").write_text(RUNS_SWEEP)
    (d / "chart.toml").write_text(CHART)
    commands = {
        "orbit": ["periodic", "dumbbell_i45_eps1.5", "--nodes", "40"],
        "optimum": ["optimize", "optimize_dumbbell_drag", "--nodes", "40", "--no-integration"],
        "branch": ["continue", "dumbbell_i45_eps1.5", "--param", "current.mean_eps", "--to",
                   "1.4", "--steps", "1", "--nodes", "40"],
        "run": ["estimate", "estimate_case1", "--set", "run.orbits=0.002", "--backend", "vm",
                "--set", "truth.segments=2", "--set", "filter.segments=2"],
        "run without a filter": ["simulate", "simulate_dumbbell_fig8", "--backend", "vm",
                                 "--set", "run.orbits=0.01", "--set", "control.mode=exact",
                                 "--set", "filter.enabled=false"],
        "sweep": ["sweep", str(d / "runs.toml"), "--workers", "0"],
        "chart": ["sweep", str(d / "chart.toml"), "--workers", "0"],
        "consistency": ["consistency", "estimate_dumbbell_fig6", "-M", "2", "--set",
                        "run.orbits=0.01", "--workers", "0", "--backend", "vm"],
    }
    out = {}
    for kind, argv in commands.items():
        path = d / f"{kind.replace(' ', '_')}.h5"
        assert main([*argv, "-o", str(path), "-q"]) == 0, kind
        out[kind] = path
    return out


KINDS = ["orbit", "optimum", "branch", "run", "run without a filter", "sweep", "chart",
         "consistency"]

# The kind each file's schema names, as tetherocp.results reads it.
FILE_KINDS = {"orbit": "orbit", "optimum": "optimum", "branch": "branch", "run": "run",
              "run without a filter": "run", "sweep": "sweep", "chart": "sweep",
              "consistency": "consistency"}


@pytest.mark.parametrize("kind", KINDS)
def test_load_any_reads_every_file_with_the_reader_its_schema_names(files, kind):
    from tetherocp.periodic.continuation import Branch
    from tetherocp.periodic.optimal import OptimalOrbit
    from tetherocp.periodic.orbit import PeriodicOrbit
    from tetherocp.results import KINDS as RESULT_KINDS
    from tetherocp.results import identify, load_any
    from tetherocp.simulation.runfile import RunFile
    from tetherocp.sweep import SweepResults

    read_as = {"orbit": PeriodicOrbit, "optimum": OptimalOrbit, "branch": Branch,
               "run": RunFile, "sweep": SweepResults, "consistency": dict}
    assert set(read_as) == set(RESULT_KINDS)
    found, schema = identify(files[kind])
    assert found == FILE_KINDS[kind]
    assert schema.startswith("tetherocp.") and "/" in schema
    assert type(load_any(files[kind])) is read_as[found]


def test_load_any_refuses_a_schema_it_has_no_reader_for(tmp_path):
    from tetherocp.io import FileFormatError
    from tetherocp.results import load_any

    path = tmp_path / "future.h5"
    with h5py.File(path, "w") as f:
        f.attrs["schema"] = "tetherocp.hologram/1"
    with pytest.raises(FileFormatError, match="no reader for schema 'tetherocp.hologram/1'"):
        load_any(path)
    with h5py.File(path, "w") as f:
        f.attrs["schema"] = "someone.else/1"
    with pytest.raises(FileFormatError, match="not a tetherocp file"):
        load_any(path)


@pytest.mark.parametrize("kind", KINDS)
def test_every_dataset_has_a_unit_and_every_matrix_its_columns(files, kind):
    missing = []
    with h5py.File(files[kind], "r") as f:
        assert f.attrs["frame"] == FRAME

        def visit(name, obj):
            if not isinstance(obj, h5py.Dataset):
                return
            if "unit" not in obj.attrs:
                missing.append(f"{name}: no unit")
            if obj.ndim >= 2:
                columns = obj.attrs.get("columns")
                if columns is None or len(columns) != obj.shape[-1]:
                    missing.append(f"{name}: {obj.shape} without {obj.shape[-1]} columns")

        f.visititems(visit)
    assert not missing, missing


def test_the_columns_name_what_they_hold(files):
    with h5py.File(files["run"], "r") as f:
        assert list(f["measurements/y"].attrs["columns"]) == [
            "tension_x_N", "tension_y_N", "tension_z_N", "gps_x_m", "gps_y_m", "gps_z_m"]
        assert list(f["measurements/y"].attrs["column_units"]) == ["N"] * 3 + ["m"] * 3
        x = f["truth/x"].attrs
        assert x["columns"][0] == "theta_1" and x["columns"][-1] == "phi_2_rate"
        assert x["column_units"][0] == "rad" and x["column_units"][-1] == \
            "rad per unit true anomaly"
        assert list(f["estimate/tip_m"].attrs["columns"]) == ["x_m", "y_m", "z_m"]
        assert f["estimate/p_diag"].attrs["column_units"][0] == "rad^2"
    with h5py.File(files["sweep"], "r") as f:
        metrics = f["table/metrics"]
        assert metrics["tip_error_mean_m"].attrs["unit"] == "m"
        assert "nondimensional" in metrics["tip_y_error_std"].attrs["unit"]
        assert f["table/values/sensors.tension_std_N"].attrs["unit"] == "N"
        assert f["traces/0/measurements/y"].attrs["columns"][0] == "tension_x_N"
    with h5py.File(files["chart"], "r") as f:
        assert list(f["grid/max_multiplier"].attrs["columns"]) == [
            "current.mean_eps=0.0", "current.mean_eps=0.5"]
    with h5py.File(files["optimum"], "r") as f:
        assert list(f["optimum/force_N"].attrs["columns"]) == ["F_x_N", "F_y_N", "F_z_N"]


# -- figures -----------------------------------------------------------------------------------
SEEDS_SWEEP = f"""
name = "described_seeds"
scenario = "{PROBLEMS / 'estimate_dumbbell_fig6.toml'}"
backend = "vm"
[overrides]
"run.orbits" = 0.01
[axes]
"run.seed" = {{range = [0, 3]}}
"""


@pytest.fixture
def figures(monkeypatch):
    """The figures the plot functions draw, kept open (they are saved and closed)."""
    import tetherocp.plots as plots

    drawn = []
    save = plots.save

    def keep(fig, path):
        fig.canvas.draw()  # the layout (legends outside the axes) is made at drawing
        drawn.append((fig, fig.canvas.get_renderer()))
        return save(fig, path)

    monkeypatch.setattr(plots, "save", keep)
    return drawn


def _draw(kind, files, tmp_path):
    from tetherocp.periodic.continuation import load_branch
    from tetherocp.periodic.optimal import load_optimum
    from tetherocp.periodic.orbit import load
    from tetherocp.plots import plot_branch, plot_optimum, plot_orbit, plot_run
    from tetherocp.simulation.runfile import load_run
    from tetherocp.sweep import plot_sweep
    from tetherocp.sweep.consistency import plot_consistency

    png = tmp_path / f"{kind.replace(' ', '_')}.png"
    if kind == "orbit":
        plot_orbit(load(files["orbit"]), png)
    elif kind == "optimum":
        plot_optimum(load_optimum(files["optimum"]), png)
    elif kind == "branch":
        plot_branch(load_branch(files["branch"]), png)
    elif kind.startswith("run"):
        plot_run(load_run(files[kind]), png)
    elif kind == "consistency":
        plot_consistency(files[kind], png)
    elif kind == "seeds":
        (tmp_path / "seeds.toml").write_text(SEEDS_SWEEP)
        out = tmp_path / "seeds.h5"
        assert main(["sweep", str(tmp_path / "seeds.toml"), "-o", str(out), "--workers", "0",
                     "-q"]) == 0
        plot_sweep(out, png)
    else:
        plot_sweep(files[kind], png)
    assert png.stat().st_size > 10_000
    return png


def _overlap(a, b) -> float:
    """Area of the intersection of two display boxes, as a fraction of ``b``'s."""
    w = min(a.x1, b.x1) - max(a.x0, b.x0)
    h = min(a.y1, b.y1) - max(a.y0, b.y0)
    return max(w, 0.0) * max(h, 0.0) / max(b.width * b.height, 1e-9)


# A unit in a label: ", unit", "(…)" or "[…]" (a word such as "dimensionless" or "count"
# counts when written so).
_UNIT = __import__("re").compile(r"(, ?\S+|\(.+\)|\[.+\])\s*$")


@pytest.mark.parametrize("kind", ["orbit", "optimum", "branch", "run", "run without a filter",
                                  "sweep", "chart", "seeds", "consistency"])
def test_every_figure_has_units_and_legends_outside_the_data(files, figures, tmp_path, kind):
    _draw(kind, files, tmp_path)
    ((fig, renderer),) = figures
    axes = [ax for ax in fig.axes if ax.get_visible() and ax.get_label() != "<colorbar>"]
    assert axes
    for ax in axes:
        if not ax.lines and not ax.collections and not ax.patches and not ax.images:
            pytest.fail(f"{kind}: an empty panel")
        ylabel = ax.get_ylabel()
        xlabel = ax.get_xlabel() or next((a.get_xlabel() for a in axes if a.get_xlabel() and
                                          a.get_shared_x_axes().joined(a, ax)), "")
        for what, text in (("x", xlabel), ("y", ylabel)):
            if what == "x" and ax.get_xticklabels() and all(
                    not t.get_text() for t in ax.get_xticklabels()) and ax.get_xticks().size:
                # bar charts of named states label their ticks instead
                pass
            assert text, f"{kind}: a panel without an {what} label"
            if not (what == "x" and kind == "consistency" and text == "state"):
                assert _UNIT.search(text), f"{kind}: {what} label {text!r} has no unit"
        legend = ax.get_legend()
        if legend is not None:
            assert _overlap(ax.get_window_extent(renderer),
                            legend.get_window_extent(renderer)) < 0.05, \
                f"{kind}: the legend covers the data"


def test_truth_and_estimate_share_a_colour_and_differ_in_style(files, figures, tmp_path):
    _draw("run", files, tmp_path)
    ((fig, _),) = figures
    lines = {line.get_label(): line for ax in fig.axes for line in ax.lines}
    for component in ("y", "z"):
        truth, est = lines[f"{component} truth"], lines[f"{component} estimate"]
        assert truth.get_color() == est.get_color()
        assert truth.get_linestyle() == "-" and est.get_linestyle() == "--"
    assert lines["y truth"].get_color() != lines["z truth"].get_color()
