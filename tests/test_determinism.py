"""One machine, one build: a run repeated with the same inputs gives the same bits.

The first half of the numerical contract (docs/testing.rst, "Numerical contract"; the tolerances
across machines and back ends are :mod:`tests.contract`'s). Checked twice, in the same
process (no state leaks from one run into the next: caches, generators, warm starts) and in
a second process (nothing depends on addresses, hash seeds, thread timing or the order in
which kernels were built or loaded).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT
from tests.contract import assert_same_bits, run_arrays
from tests.data.make_loop_reference import scenario_of
from tetherocp.codegen import find_compiler
from tetherocp.simulation import build_experiment, run

pytestmark = pytest.mark.contract

BACKENDS = ["vm", "c"] if find_compiler() is not None else ["vm"]

#: Filtered feedback on the dumbbell (truth, sensors, filter, controller, NEES), the n = 8
#: filter in closed loop (compiled only: the VM takes minutes for it), and the n = 8
#: filter's ensemble start-up (its members' draws from their own generator); compiled in
#: the default (native) build, and the n = 8 loop also in the portable one
#: (``$TETHEROCP_BUILD``, docs/guide/codegen.rst).
CASES = [("filtered", b, (), "native") for b in BACKENDS] + [
    pytest.param("case4_filtered", BACKENDS[-1], (), "native", marks=pytest.mark.slow),
    pytest.param("case4_filtered", BACKENDS[-1], (), "portable", marks=pytest.mark.slow),
    pytest.param("diverged_estimate", BACKENDS[-1],
                 (("filter.startup", "ensemble"), ("filter.startup_s", 60.0),
                  ("filter.startup_members", 100)), "native", marks=pytest.mark.slow)]
PARAMS = ("name", "backend", "overrides", "build")

_CHILD = """
import sys
import numpy as np
sys.path.insert(0, {root!r})
from tests.contract import run_arrays
from tests.data.make_loop_reference import scenario_of
from tetherocp.simulation import build_experiment, run
scenario = scenario_of({name!r}).with_values({overrides!r})
got = run_arrays(run(build_experiment(scenario), backend={backend!r}))
np.savez({out!r}, **got)
"""


def _run(name: str, backend: str, overrides) -> dict:
    scenario = scenario_of(name).with_values(list(overrides))
    return run_arrays(run(build_experiment(scenario), backend=backend))


@pytest.mark.parametrize(PARAMS, CASES)
def test_a_run_repeated_in_one_process_gives_the_same_bits(name, backend, overrides, build,
                                                           monkeypatch):
    monkeypatch.setenv("TETHEROCP_BUILD", build)
    assert_same_bits(_run(name, backend, overrides), _run(name, backend, overrides), name)


@pytest.mark.parametrize(PARAMS, CASES)
def test_a_run_in_another_process_gives_the_same_bits(name, backend, overrides, build,
                                                      tmp_path, monkeypatch):
    monkeypatch.setenv("TETHEROCP_BUILD", build)
    out = tmp_path / "run.npz"
    code = _CHILD.format(root=str(ROOT), name=name, backend=backend, out=str(out),
                         overrides=list(overrides))
    # Another hash seed too: nothing may depend on the iteration order of sets or dicts
    # of strings.
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=Path(tmp_path),
                   timeout=600)
    with np.load(out) as data:
        other = {key: data[key] for key in data.files}
    assert_same_bits(other, _run(name, backend, overrides), name)
