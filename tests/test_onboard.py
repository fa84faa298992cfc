"""The standalone C99 onboard export: builds warning-free, runs, and equals the Python path.

Oracle: the Python closed loop (:func:`tetherocp.simulation.run` in CasADi's VM) on the
same scenario. The exported program is fed that run's measurements on stdin and must
return the same control. The C code performs the same operations as the VM (see
tests/test_backends.py), and the numbers cross the pipe as 17 significant digits (exact
round trip), so agreement is to rounding: the suite's whole-run contract
(:mod:`tests.contract`), which leaves room for a compiler that contracts multiply-adds at
-O2 and another libm.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess

import numpy as np
import pytest

from tests.conftest import PROBLEMS
from tests.contract import assert_run_close, run_contract
from tetherocp.cli.codegen import register
from tetherocp.onboard.export import export_onboard, mark_unused_parameters
from tetherocp.problem import ProblemError
from tetherocp.scenario import load_scenario
from tetherocp.simulation import build_experiment, run

pytestmark = pytest.mark.contract

SCENARIO = PROBLEMS / "simulate_dumbbell_fig8.toml"
CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
CFLAGS = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror"]

needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler on this machine")


def _parser():
    parser = argparse.ArgumentParser(prog="tetherocp")
    register(parser.add_subparsers(dest="command"))
    return parser


@pytest.fixture(scope="module")
def program(tmp_path_factory):
    """The dumbbell closed-loop export, written through the CLI handler and compiled."""
    if CC is None:
        pytest.skip("no C compiler on this machine")
    out = tmp_path_factory.mktemp("onboard")
    args = _parser().parse_args(["codegen", str(SCENARIO), "--onboard", "-o", str(out)])
    assert args.func(args) == 0
    sources = ["main.c", "onboard.c", "onboard_data.c", "onboard_kernels.c"]
    proc = subprocess.run([CC, *CFLAGS, "-o", "onboard", *sources, "-lm"], cwd=out,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stderr == ""  # not even a note
    return out / "onboard"


@needs_cc
def test_export_contents(program):
    out = program.parent
    names = {p.name for p in out.iterdir()}
    assert {"onboard_kernels.c", "onboard_kernels.h", "onboard.h", "onboard.c",
            "onboard_data.h", "onboard_data.c", "main.c", "Makefile"} <= names
    header = (out / "onboard.h").read_text()
    # buffers sized by CasADi's generated work-size macros, not by numbers of ours
    assert "onboard_step_SZ_W" in header and "casadi_real w[ONBOARD_SZ_W];" in header
    kernels = (out / "onboard_kernels.c").read_text()
    for forbidden in ("malloc", "calloc", "#include <Python.h>"):
        assert forbidden not in kernels
    data = (out / "onboard_data.c").read_text()
    assert "onboard_eref_a" in data and "onboard_reference_x" in data


@needs_cc
def test_stdin_mode_equals_python_loop(program):
    scenario = load_scenario(SCENARIO).with_value("run.orbits", 0.05)
    exp = build_experiment(scenario)
    result = run(exp, backend="vm")
    ys = {int(s): result.y[i] for i, s in enumerate(result.step) if np.all(np.isfinite(result.y[i]))}
    assert len(ys) > 20
    lines = []
    for k in range(exp.steps + 1):
        y = ys.get(k, np.zeros(exp.ukf.ny))
        values = [k * exp.h, *y, 1.0 if k in ys else 0.0]
        lines.append(" ".join(repr(float(v)) for v in values))
    proc = subprocess.run([str(program), "--stdin"], input="\n".join(lines) + "\n",
                          capture_output=True, text=True, timeout=60, check=True)
    u = np.array([float(v) for v in proc.stdout.split()])
    assert u.size == exp.steps + 1
    assert_run_close({"step": result.step, "nu": result.nu, "u": u[result.step]}, result,
                     "onboard --stdin", **run_contract(exp))
    # the control is feedback, not the reference law
    assert np.abs(result.u - result.u_ref).max() > 1e-3


@needs_cc
def test_builtin_closed_loop_runs(program):
    proc = subprocess.run([str(program), "200"], capture_output=True, text=True, timeout=60,
                          check=True)
    header, *lines = proc.stdout.splitlines()
    # the columns are named, with their units, on a comment line loadtxt skips
    assert header == "# step nu_rad u_eps theta_truth_rad theta_estimate_rad"
    rows = np.array([[float(v) for v in line.split()] for line in lines])
    assert rows.shape == (21, 5)  # a line per measurement, steps 0, 10, ... 200
    assert np.all(np.isfinite(rows))
    # the estimate of theta converges towards the truth from its N(0, 0.1) initial error
    assert abs(rows[-1, 3] - rows[-1, 4]) < abs(rows[0, 3] - rows[0, 4]) + 0.05


@needs_cc
def test_help_helps_and_bad_arguments_are_refused(program):
    proc = subprocess.run([str(program), "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.startswith("usage: onboard")
    assert "--stdin" in proc.stdout and "theta_estimate_rad" in proc.stdout
    assert "exit status" in proc.stdout and proc.stderr == ""
    for bad in (["--stepz"], ["ten"], ["10", "-3"], ["1", "2", "3"]):
        proc = subprocess.run([str(program), *bad], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and proc.stdout == "" and "usage" in proc.stderr, bad


@needs_cc
def test_stdin_rejects_short_lines(program):
    proc = subprocess.run([str(program), "--stdin"], input="0.0 1.0\n", capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "expected" in proc.stderr


def test_export_from_problem_file(tmp_path):
    """A problem file: default settings; its stored orbit makes it a closed loop."""
    result = export_onboard(PROBLEMS / "dumbbell_i25_eps1.2_var.toml", tmp_path / "p")
    assert result.scenario.control.mode == "filtered"
    assert (result.nx, result.ny) == (4, 3)
    assert result.work["onboard_step"][3] > 0  # work vector size reported


def test_bad_input_raises_problem_error(tmp_path):
    with pytest.raises(ProblemError, match="cannot read"):
        export_onboard(tmp_path / "missing.toml", tmp_path / "out")
    args = _parser().parse_args(["codegen", str(SCENARIO), "--onboard"])
    with pytest.raises(ProblemError, match="-o DIR"):
        args.func(args)
    exact = load_scenario(SCENARIO).with_value("control.mode", "exact")
    with pytest.raises(ProblemError, match="exact"):
        export_onboard(exact, tmp_path / "out")


def test_mark_unused_parameters():
    src = ("static int f(const double** arg, double** res, long* iw, double* w, int mem) {\n"
           "  res[0][0] = arg[0][0];\n  return 0;\n}\n"
           "void g(int mem) {\n}\n"
           "double h(double x) { return x*x;}\n")
    out = mark_unused_parameters(src)
    assert "  (void)iw; (void)w; (void)mem;\n  res[0][0]" in out
    assert "void g(int mem) {\n  (void)mem;\n}" in out
    assert "double h(double x) { return x*x;}" in out  # one-line definitions untouched


def test_mark_unused_parameters_reads_continued_headers_and_conditionals():
    src = ("void two(int a,\n    int b) {\n  *(&a) = 0;\n}\n"
           "int printing(int d, int n) {\n#ifdef CASADI_SNPRINTF\n  return d + n;\n#else\n"
           "  return n;\n#endif\n}\n"
           "double both(double x) {\n#if __STDC_VERSION__ < 199901L\n  return x;\n#else\n"
           "  return -x;\n#endif\n}\n")
    out = mark_unused_parameters(src)
    assert "void two(int a,\n    int b) {\n  (void)b;\n" in out
    assert "int printing(int d, int n) {\n  (void)d;\n#ifdef" in out  # unused without it
    assert "double both(double x) {\n#if" in out  # used in every branch


#: A dumbbell NMPC loop whose current sits on its upper limit for a while.
NMPC = {"control.law": "nmpc", "control.interval_steps": 30, "control.rk4_steps": 3,
        "control.horizon_steps": 8, "current.max_eps": 1.85, "run.orbits": 0.05}


@pytest.fixture(scope="module")
def nmpc_program(tmp_path_factory):
    """The NMPC closed-loop export (real-time iteration with qrqp in C), compiled."""
    if CC is None:
        pytest.skip("no C compiler on this machine")
    out = tmp_path_factory.mktemp("onboard_nmpc")
    result = export_onboard(load_scenario(SCENARIO).with_values(NMPC), out)
    assert "onboard_nmpc_rti" in result.work
    sources = ["main.c", "onboard.c", "onboard_data.c", "onboard_kernels.c"]
    proc = subprocess.run([CC, *CFLAGS, "-o", "onboard", *sources, "-lm"], cwd=out,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stderr == ""
    kernels = (out / "onboard_kernels.c").read_text()
    assert "malloc" not in kernels and "calloc" not in kernels
    return out / "onboard"


@needs_cc
@pytest.mark.parametrize("backend", ["vm", "c"])
def test_nmpc_export_equals_the_loop(nmpc_program, backend):
    exp = build_experiment(load_scenario(SCENARIO).with_values(NMPC))
    result = run(exp, backend=backend)
    ys = {int(s): result.y[i] for i, s in enumerate(result.step)
          if np.all(np.isfinite(result.y[i]))}
    lines = []
    for k in range(exp.steps + 1):
        values = [k * exp.h, *ys.get(k, np.zeros(exp.ukf.ny)), 1.0 if k in ys else 0.0]
        lines.append(" ".join(repr(float(v)) for v in values))
    proc = subprocess.run([str(nmpc_program), "--stdin"], input="\n".join(lines) + "\n",
                          capture_output=True, text=True, timeout=60, check=True)
    u = np.array([float(v) for v in proc.stdout.split()])
    assert u.size == exp.steps + 1
    assert_run_close({"step": result.step, "nu": result.nu, "u": u[result.step]}, result,
                     "onboard NMPC --stdin", **run_contract(exp))
    lo, hi = exp.scenario.problem.current.limits
    assert np.all((u >= lo) & (u <= hi)) and np.sum(u >= hi - 1e-9) >= 3  # on its limit
