"""Model-agnostic periodic-orbit core on systems with known answers.

Oracles: the analytic periodic solution and monodromy of a forced linear oscillator;
for the forced damped Duffing oscillator, an independent 1e-12 integration of the orbit
and of its variational equations, and Liouville's formula det(Phi(T)) = exp(-c T) (the
trace of the Jacobian is the constant -c); for the monodromy, y' = i w y (exact
amplification 1 for every w) and, for the flexible n = 8 Fig. 9 orbit whose lateral modes
the orbit's grid does not resolve, the integrated monodromy at node counts where the
global scheme failed. Tolerances are stated with their reason.
"""


import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from tests.conftest import PROBLEMS
from tests.contract import assert_converged_close
from tetherocp.codegen.compiler import find_compiler
from tetherocp.collocation import (
    PeriodicCollocation,
    floquet_exponents,
    floquet_multipliers,
    monodromy_by_integration,
)
from tetherocp.periodic.family import family_parameters

TWO_PI = 2 * np.pi
SOLVERS = ["ipopt", "newton"]

# --------------------------------------------------------------------------- systems
W0 = 1.37  # not an integer: x'' + w0^2 x = a sin(2 nu) has a unique 2 pi-periodic orbit


def linear_oscillator():
    x = ca.SX.sym("x", 2)
    nu = ca.SX.sym("nu")
    p = ca.SX.sym("p", 1)  # p = [a], forcing amplitude
    xdot = ca.vertcat(x[1], -(W0**2) * x[0] + p[0] * ca.sin(2 * nu))
    return ca.Function("linosc", [x, nu, p], [xdot])


def linear_exact(nu, a):
    amp = a / (W0**2 - 4.0)
    return np.stack([amp * np.sin(2 * nu), 2 * amp * np.cos(2 * nu)], axis=-1)


C_D, K_D, B_D = 0.2, 1.0, 1.0  # Duffing damping, stiffness, cubic stiffness


def duffing():
    x = ca.SX.sym("x", 2)
    nu = ca.SX.sym("nu")
    p = ca.SX.sym("p", 1)  # p = [F], forcing amplitude
    xdot = ca.vertcat(x[1], -C_D * x[1] - K_D * x[0] - B_D * x[0] ** 3 + p[0] * ca.cos(nu))
    return ca.Function("duffing", [x, nu, p], [xdot])


def duffing_numpy(nu, y, force):
    return [y[1], -C_D * y[1] - K_D * y[0] - B_D * y[0] ** 3 + force * np.cos(nu)]


F_D = 2.0  # strongly nonlinear (amplitude ~1.46, cubic term ~3x the linear one)


@pytest.fixture(scope="module")
def duffing_reference():
    """Orbit (Newton, N = 150) and integrated monodromy, shared by several tests."""
    rhs = duffing()
    pc = PeriodicCollocation(rhs, 2, nodes=150, n_param=1, solver="newton")
    res = pc.solve(np.zeros(2), [F_D])
    assert res.success, res.status
    m_int = monodromy_by_integration(rhs, res.x[0], [F_D], TWO_PI)
    return rhs, res, m_int


# --------------------------------------------------------------------------- linear
@pytest.mark.parametrize("solver", SOLVERS)
def test_linear_forced_oscillator_orbit_and_monodromy(solver):
    a = 0.7
    pc = PeriodicCollocation(linear_oscillator(), 2, nodes=60, n_param=1, solver=solver)
    res = pc.solve(np.zeros((61, 2)), [a])
    assert res.success and res.status == "Solve_Succeeded"
    assert res.x.shape == (61, 2) and res.nu.shape == (61,)
    assert res.nu[0] == 0 and res.nu[-1] == pytest.approx(TWO_PI, rel=1e-15)
    # The exact orbit is entire in nu, so at N = 60 the LGL truncation error is far
    # below round-off; what remains is the residual round-off (~1e-12) amplified by the
    # O(1) inverse of the collocation operator: 1e-10 has a safety factor of ~100.
    np.testing.assert_allclose(res.x, linear_exact(res.nu, a), rtol=0, atol=1e-10)
    assert np.array_equal(res.x[0], res.x[-1])
    assert res.max_residual < 1e-10
    # Between the nodes, the barycentric interpolant is as accurate.
    nu = np.linspace(0, TWO_PI, 97)
    np.testing.assert_allclose(res.interpolate(nu), linear_exact(nu, a), atol=1e-10)

    # Monodromy: Phi(2 pi) = expm(A 2 pi) for the constant A = [[0, 1], [-w0^2, 0]].
    a_mat = np.array([[0.0, 1.0], [-(W0**2), 0.0]])
    exact = expm(a_mat * TWO_PI)
    # The fundamental solution is entire too: 1e-10 is round-off with margin.
    np.testing.assert_allclose(pc.monodromy(res.x, [a]), exact, rtol=0, atol=1e-10)
    # Independent integration at rtol = atol = 1e-12 over one period: global error
    # ~1e-11 for this O(1) rotation.
    for method, tol in (("dop853", 1e-10), ("cvodes", 1e-9)):
        m_int = monodromy_by_integration(linear_oscillator(), res.x[0], [a], method=method)
        np.testing.assert_allclose(m_int, exact, rtol=0, atol=tol, err_msg=method)
    # Multipliers of a conservative linear system: exp(+-i w0 2 pi), modulus 1.
    mu = floquet_multipliers(exact)
    np.testing.assert_allclose(np.abs(mu), 1.0, atol=1e-12)
    # Exponents log(mu)/T: real part 0, imaginary part +-w0 modulo 1 (principal log).
    exps = floquet_exponents(mu, TWO_PI)
    np.testing.assert_allclose(exps.real, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.sort(exps.imag), [-(W0 - 1), W0 - 1], atol=1e-12)


def test_rhs_without_parameters():
    # n_param = 0 works with an empty p input and with a two-input (x, nu) Function.
    x = ca.SX.sym("x", 2)
    nu = ca.SX.sym("nu")
    xdot = ca.vertcat(x[1], -(W0**2) * x[0] + 0.7 * ca.sin(2 * nu))
    for rhs in (ca.Function("f3", [x, nu, ca.SX.sym("p", 0)], [xdot]),
                ca.Function("f2", [x, nu], [xdot])):
        pc = PeriodicCollocation(rhs, 2, nodes=40, solver="newton")
        res = pc.solve(np.zeros(2))
        assert res.success
        np.testing.assert_allclose(res.x, linear_exact(res.nu, 0.7), atol=1e-10)


# --------------------------------------------------------------------------- Duffing
@pytest.mark.parametrize("solver", SOLVERS)
def test_duffing_orbit_is_periodic_under_integration(solver):
    pc = PeriodicCollocation(duffing(), 2, nodes=80, n_param=1, solver=solver)
    res = pc.solve(np.zeros(2), [F_D])
    assert res.success, res.status
    sol = solve_ivp(duffing_numpy, (0, TWO_PI), res.x[0], args=(F_D,), method="DOP853",
                    rtol=1e-12, atol=1e-12, dense_output=True)
    # Integration error ~1e-11 plus the collocation error at N = 80 (~1e-12 from the
    # convergence study): 1e-9 is a safe bound that a wrong orbit misses by far (a
    # non-periodic start point with the same amplitude returns O(1) away).
    np.testing.assert_allclose(sol.y[:, -1], res.x[0], rtol=0, atol=1e-9)
    nu = np.linspace(0, TWO_PI, 50)
    np.testing.assert_allclose(res.interpolate(nu), sol.sol(nu).T, rtol=0, atol=1e-9)
    # The node-0 rows were not imposed; their defect is a discretisation indicator and
    # must be small on a resolved orbit (1e-8 at N = 80 here, 4e-3 at N = 40).
    assert res.node0_defect < 1e-6


def test_duffing_multipliers_and_liouville(duffing_reference):
    rhs, res, m_int = duffing_reference
    pc = PeriodicCollocation(rhs, 2, nodes=150, n_param=1, solver="newton")
    m_col = pc.monodromy(res.x, [F_D])
    mu_col, mu_int = floquet_multipliers(m_col), floquet_multipliers(m_int)
    # Both are ~1e-11 accurate (spectral collocation at N = 150; 1e-12 integration).
    np.testing.assert_allclose(mu_col, mu_int, rtol=0, atol=1e-8)
    # Liouville: det Phi(T) = exp(int tr A) = exp(-c T) exactly, for any orbit.
    # Relative 1e-10: round-off of a 2x2 determinant of O(1) entries plus the ~1e-11
    # discretisation / integration errors.
    liouville = np.exp(-C_D * TWO_PI)
    assert np.linalg.det(m_col) == pytest.approx(liouville, rel=1e-10)
    assert np.linalg.det(m_int) == pytest.approx(liouville, rel=1e-10)
    assert abs(np.prod(mu_col) - liouville) < 1e-10
    # Sorted by modulus, complex dtype.
    assert mu_col.dtype == complex and np.all(np.diff(np.abs(mu_col)) <= 1e-12)


def test_monodromy_linear_solvers_agree(duffing_reference):
    rhs, res, _ = duffing_reference
    pc = PeriodicCollocation(rhs, 2, nodes=150, n_param=1, solver="newton")
    m_dense = pc.monodromy(res.x, [F_D], method="dense")
    m_gmres = pc.monodromy(res.x, [F_D], method="gmres")
    assert pc.last_monodromy_stats.get("gmres_iterations", 0) > 0
    assert "dense_factorizations" not in pc.last_monodromy_stats
    # GMRES is run to 1e-14 relative residual: agreement to round-off level.
    np.testing.assert_allclose(m_gmres, m_dense, rtol=0, atol=1e-11)


def test_integrated_monodromy_compiled_and_vm_agree(duffing_reference):
    # The integrated monodromy's f and A run compiled by default; the virtual machine
    # evaluates the same expression graph, so DOP853 takes the same steps: round-off.
    rhs, res, m_int = duffing_reference
    m_vm = monodromy_by_integration(rhs, res.x[0], [F_D], TWO_PI, backend="vm")
    np.testing.assert_allclose(m_vm, m_int, rtol=0, atol=1e-12)


def test_multipliers_converge_with_node_count(duffing_reference):
    rhs, _, m_ref = duffing_reference
    mu_ref = floquet_multipliers(m_ref)
    errs = {}
    for n in (20, 40, 80, 150):
        pc = PeriodicCollocation(rhs, 2, nodes=n, n_param=1, solver="newton")
        res = pc.solve(np.zeros(2), [F_D])
        assert res.success, (n, res.status)
        errs[n] = np.max(np.abs(floquet_multipliers(pc.monodromy(res.x, [F_D])) - mu_ref))
    # Spectral convergence (analytic orbit): observed 7e-3, 2e-6, 1e-11, 9e-12 (the
    # monodromy is resolved on its own grid, so this is the orbit polynomial's error).
    # Each doubling must gain >= 100x until the ~1e-11 floor of the integrated reference.
    assert errs[40] < 1e-2 * errs[20]
    assert errs[80] < 1e-9
    assert errs[150] < 1e-9
    assert errs[20] > 1e-4  # coarse grid visibly under-resolved: the study is not vacuous


# --------------------------------------------------------------------------- monodromy
def rotation(second_order: bool):
    """y' = i w y as a real system: (u, v) rotating at w, or u'' = -w^2 u; p = [w]."""
    x = ca.SX.sym("x", 2)
    nu = ca.SX.sym("nu")
    p = ca.SX.sym("p", 1)
    if second_order:  # A = [[0, 1], [-w^2, 0]]: the q-eliminated path
        xdot = ca.vertcat(x[1], -p[0] ** 2 * x[0])
    else:  # A = [[0, -w], [w, 0]]: the general path
        xdot = ca.vertcat(-p[0] * x[1], p[0] * x[0])
    return ca.Function("rotation", [x, nu, p], [xdot])


def rotation_exact(w, second_order: bool):
    c, s = np.cos(TWO_PI * w), np.sin(TWO_PI * w)
    if second_order:
        return np.array([[c, s / w], [-w * s, c]])
    return np.array([[c, -s], [s, c]])


# Under-resolved (w pi / N > ~0.76 at N = 150, i.e. w > 36) and resolved frequencies,
# none an integer or half-integer (the exact multipliers exp(+-2 pi i w) stay apart).
W_UNDER = [40.3, 46.4, 54.45, 61.08, 64.6, 90.7, 124.4]
W_RESOLVED = [0.37, 1.73, 7.3, 19.9, 27.6]


def test_lobatto_integration_matrix_is_exact():
    from tetherocp.collocation.lgl import lgl
    from tetherocp.collocation.monodromy import lobatto_integration_matrix

    tau, q = lobatto_integration_matrix(10)
    np.testing.assert_array_equal(tau, lgl(10).tau)
    # Row k integrates the interpolant from -1 to tau_k: exact for degree <= 10 (and the
    # last row is the LGL quadrature); round-off of sums of O(1) terms: 1e-14.
    for d in range(11):
        np.testing.assert_allclose(q @ tau**d, (tau ** (d + 1) - (-1.0) ** (d + 1)) / (d + 1),
                                   rtol=0, atol=1e-14)
    np.testing.assert_allclose(q[-1], lgl(10).weights, rtol=0, atol=1e-15)
    assert np.all(q[0] == 0)


@pytest.mark.parametrize("second_order", [False, True])
def test_monodromy_amplification_oracle(second_order):
    # y' = i w y: the exact amplification over one period is |y(2 pi)| / |y(0)| = 1 for
    # every w, so the monodromy's largest |mu| must be 1 whatever the resolution.
    pc = PeriodicCollocation(rotation(second_order), 2, nodes=150, n_param=1)
    assert pc._second_order == second_order
    x0 = np.zeros((151, 2))  # linear system: the "orbit" does not matter
    for w in W_RESOLVED + W_UNDER:
        m = pc.monodromy(x0, [w])
        stats = pc.last_monodromy_stats
        assert stats["method"] == "segmented" and stats["error_estimate"] <= 1e-12
        # Lobatto IIIA's stability function is a diagonal Pade approximant, |R(iy)| = 1:
        # the modulus is exact to round-off of K ~ 10..500 products of 2x2 matrices.
        assert np.max(np.abs(floquet_multipliers(m))) == pytest.approx(1.0, abs=1e-12), w
        # ... and the phase too: relative 1e-12 target; 1e-10 leaves a factor 100.
        exact = rotation_exact(w, second_order)
        np.testing.assert_allclose(m, exact, rtol=0, atol=1e-10 * np.max(np.abs(exact)),
                                   err_msg=f"w = {w}")
    # The diagnosis: the global scheme (orbit's nodes, node 0's rows dropped) is exact for
    # resolved modes but multiplies under-resolved ones by a factor that swings with w
    # (observed at N = 150: 0.73 at w = 46.4, 8.1 at w = 61.08, 0.02 at w = 124.4): the
    # cause of the spurious multipliers of the flexible tether.
    for w in W_RESOLVED:
        amp = np.max(np.abs(floquet_multipliers(pc.monodromy(x0, [w], method="global"))))
        assert amp == pytest.approx(1.0, abs=1e-10), w
    amps = [np.max(np.abs(floquet_multipliers(pc.monodromy(x0, [w], method="global"))))
            for w in W_UNDER]
    assert max(amps) > 2.0 and min(amps) < 0.5


def test_segmented_monodromy_elimination_and_check():
    rhs = duffing()
    pc = PeriodicCollocation(rhs, 2, nodes=80, n_param=1)
    assert pc._second_order  # x = [x, x'] with A = [[0, 1], [., .]]
    res = pc.solve(np.zeros(2), [F_D])
    m_fast = pc.monodromy(res.x, [F_D])
    stats = dict(pc.last_monodromy_stats)
    pc._second_order = False  # same equations without eliminating the q stages
    m_full = pc.monodromy(res.x, [F_D])
    # The elimination is exact algebra: the two agree to round-off.
    np.testing.assert_allclose(m_fast, m_full, rtol=0, atol=1e-13)
    assert stats["segments"] % 2 == 0 and stats["degree"] == 10
    # The K and K/2 results differ by the K/2 result's error (~4^m times the K one's).
    assert stats["error_estimate"] == pytest.approx(stats["check_difference"] / (4.0**10 - 1))
    assert stats["error_estimate"] <= 1e-12
    # A looser tol takes fewer sub-intervals.
    pc.monodromy(res.x, [F_D], tol=1e-6)
    assert pc.last_monodromy_stats["segments"] < stats["segments"]
    with pytest.raises(ValueError, match="method"):
        pc.monodromy(res.x, [F_D], method="shooting")


@pytest.fixture(scope="module")
def fig9_orbit():
    """The flexible n = 8 Fig. 9 orbit at N = 150 and its integrated monodromy."""
    import tetherocp
    from tetherocp.periodic import orbit

    problem = tetherocp.load_problem(PROBLEMS / "flexible_n8_fig9.toml")
    orb = orbit.solve(problem, 150, stability=())
    p = family_parameters(problem)
    m_int = monodromy_by_integration(orbit.collocation_for(problem, 150).rhs, orb.x[0], p)
    return problem, orb, p, m_int


def _set_distance(a, b):
    """Hausdorff distance of two multiplier sets (no pairing by sort order needed)."""
    d = np.abs(a[:, None] - b[None, :])
    return max(np.max(np.min(d, axis=1)), np.max(np.min(d, axis=0)))


@pytest.mark.slow
def test_flexible_fig9_multipliers_at_every_node_count(fig9_orbit):
    # The case that failed: with the global scheme max |mu| was 1.0011651 at N = 140 but
    # 1.10, 1.47, 1.026, 3.8 at N = 145, 150, 155, 160 (lateral modes up to |eig A| = 65,
    # under-resolved). Each N re-solves the orbit from the N = 150 one.
    from tetherocp.periodic import orbit

    problem, orb, p, m_int = fig9_orbit
    mu_int = floquet_multipliers(m_int)
    for n in (140, 145, 150, 155, 160):
        colloc = orbit.collocation_for(problem, n)
        res = colloc.solve(orb.interpolate(colloc.nu), p)
        assert res.success, (n, res.status)
        mu = floquet_multipliers(colloc.monodromy(res.x, p))
        # DOP853 at 1e-12 is accurate to ~1e-10 in these multipliers (measured against a
        # converged segmented reference), the orbits at these N agree to ~1e-11 and the
        # segmented monodromy's target is 1e-12: 1e-8 is a wide margin that a spurious
        # multiplier (the global scheme's were >= 2e-2 off) misses by far.
        assert _set_distance(mu, mu_int) < 1e-8, n
        assert abs(mu[0]) == pytest.approx(1.0011651, abs=1e-7)


# --------------------------------------------------------------------------- Jacobians
def _reference_jacobian(pc, rhs, z, p):
    """Plain CasADi AD of an independently written residual (all nodes, drop row 0)."""
    n, nx = pc.n, pc.nx
    zs = ca.SX.sym("z", nx, n)
    xs = ca.horzcat(zs[:, -1], zs)  # X_0 = X_N
    d = ca.DM(pc.grid.D)
    fs = ca.horzcat(*[rhs(xs[:, k], pc.nu[k], p) for k in range(n + 1)])
    r = (ca.mtimes(xs, d.T) - pc.period / 2 * fs)[:, 1:]
    lam = ca.SX.sym("lam", nx * n)
    jac = ca.Function("J", [zs], [ca.jacobian(ca.vec(r), ca.vec(zs))])
    hess = ca.Function("H", [zs, lam], [ca.hessian(ca.dot(lam, ca.vec(r)), ca.vec(zs))[0]])
    return np.array(jac(z)), hess


@pytest.mark.parametrize("solver", SOLVERS)
def test_assembled_jacobian_matches_ad(solver):
    # The Jacobian is assembled (kron(D, I) - (T/2) blockdiag(A_k)) rather than taken by
    # AD, and for IPOPT passed through CasADi's custom_jacobian: check it, and IPOPT's
    # Lagrangian Hessian, against plain AD at a random point (pure round-off: 1e-12
    # relative to the largest entry ~N^2).
    rhs = duffing()
    pc = PeriodicCollocation(rhs, 2, nodes=8, n_param=1, solver=solver)
    rng = np.random.default_rng(3)
    z = rng.standard_normal((2, pc.n))
    p = [0.8]
    j_ref, hess_ref = _reference_jacobian(pc, rhs, z, p)
    scale = np.max(np.abs(j_ref))
    if solver == "ipopt":
        jac_g = pc.nlpsol.get_function("nlp_jac_g")
        j = np.array(jac_g(z.T.ravel(), p)[1])
        lam = rng.standard_normal(2 * pc.n)
        h = np.array(pc.nlpsol.get_function("nlp_hess_l")(z.T.ravel(), p, 0.0, lam))
        h_ref = np.triu(np.array(hess_ref(z, lam)))
        np.testing.assert_allclose(np.triu(h), h_ref, rtol=0, atol=1e-12)
    else:
        a = np.array(pc._f_jac(z, p)[1])
        j = pc._assemble(pc._d_per, a)
    np.testing.assert_allclose(j, j_ref, rtol=0, atol=1e-12 * scale)


def test_dropping_node0_rows_makes_newton_and_monodromy_consistent():
    # Why node 0's rows are dropped: the periodic Jacobian J differs from the "global"
    # monodromy's (initial-value) matrix K only in the wrap column block, so by the matrix determinant
    # lemma det J = det K det(I - Phi_N) exactly, at any point (not only on an orbit):
    # J is singular exactly when the collocated monodromy has a multiplier 1.
    rhs = duffing()
    pc = PeriodicCollocation(rhs, 2, nodes=12, n_param=1, solver="newton")
    rng = np.random.default_rng(7)
    z = rng.standard_normal((pc.n, 2))
    x_nodes = np.vstack([z[-1:], z])
    a = np.array(pc._f_jac(z.T, [0.8])[1])
    sign_j, logdet_j = np.linalg.slogdet(pc._assemble(pc._d_per, a))
    sign_k, logdet_k = np.linalg.slogdet(pc._assemble(pc._d_ivp, a))
    phi_n = pc.monodromy(x_nodes, [0.8], method="global")
    sign_m, logdet_m = np.linalg.slogdet(np.eye(2) - phi_n)
    assert sign_j == sign_k * sign_m
    # log-determinants of ~24x24 matrices with entries up to ~N^2: round-off ~1e-12.
    assert logdet_j == pytest.approx(logdet_k + logdet_m, abs=1e-9)


def _random_second_order_blocks(nx, n, rng):
    """A (nx, N nx) side by side, each A_k = [[0, I], [G_k, H_k]] with random G_k, H_k."""
    n2 = nx // 2
    blocks = np.zeros((n, nx, nx))
    blocks[:, :n2, n2:] = np.eye(n2)
    blocks[:, n2:] = rng.standard_normal((n, n2, nx))
    return blocks.transpose(1, 0, 2).reshape(nx, n * nx)


@pytest.mark.parametrize("which", ["per", "ivp"])
def test_second_order_elimination_solves_the_full_system(which):
    # The dense solve eliminates the q rows (x_v = (D x_q - b_q) / h) and factorises an
    # N nx / 2 matrix: it must return the solution of the full N nx system. Checked on
    # random [[0, I], [G, H]] blocks (4 states: G, H couple the components) against
    # LAPACK on the assembled matrix: both are backward stable, so they agree to the
    # forward-error bound, a small multiple of cond(J) * eps relative.
    x, nu = ca.SX.sym("x", 4), ca.SX.sym("nu")
    rhs = ca.Function("f4", [x, nu, ca.SX.sym("p", 0)],
                      [ca.vertcat(x[2:], -x[:2] + 0.1 * ca.sin(nu))])
    pc = PeriodicCollocation(rhs, 4, nodes=30)
    assert pc._second_order and pc.dense_size == 60
    rng = np.random.default_rng(11)
    a = _random_second_order_blocks(4, pc.n, rng)
    b = rng.standard_normal((4 * pc.n, 3))
    x = pc._factorize_second_order(which, a)(b)
    jac = pc._assemble(pc._dmat[which], a)
    ref = np.linalg.solve(jac, b)
    bound = 10 * np.linalg.cond(jac) * np.finfo(float).eps * np.max(np.abs(ref))
    np.testing.assert_allclose(x, ref, rtol=0, atol=bound)


def test_dense_newton_with_and_without_elimination_agree(duffing_reference):
    # The same Newton iteration with the eliminated (N nx / 2) and the full (N nx) dense
    # solve: the same orbit to round-off times the conditioning.
    rhs, res, _ = duffing_reference
    pc = PeriodicCollocation(rhs, 2, nodes=150, n_param=1, options={"linear_solver": "dense"})
    eliminated = pc.solve(np.zeros(2), [F_D])
    pc._second_order = False
    full = pc.solve(np.zeros(2), [F_D])
    assert eliminated.success and full.success
    assert eliminated.iterations == full.iterations
    np.testing.assert_allclose(eliminated.x, full.x, rtol=0, atol=1e-11)
    np.testing.assert_allclose(eliminated.x, res.x, rtol=0, atol=1e-11)


def test_gmres_several_right_hand_sides():
    from tetherocp.collocation.krylov import gmres

    rng = np.random.default_rng(0)
    a = 3 * np.eye(60) + rng.standard_normal((60, 60)) / 8
    b = rng.standard_normal((60, 3))
    b[:, 1] = 0.0  # an already-solved column must stay exactly zero
    tol = np.full(3, 1e-12)
    x, ok, its = gmres(lambda v: a @ v, lambda v: v / 3, b, tol, maxiter=60)
    assert ok and 0 < its <= 60
    assert np.all(x[:, 1] == 0.0)
    # 2-norm residual <= 1e-12 per column, and a has condition number ~3: x to ~1e-12.
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=0, atol=1e-11)


def test_newton_linear_solvers_and_gmres_fallback():
    rhs = duffing()
    sols = {}
    for ls in ("dense", "gmres"):
        pc = PeriodicCollocation(rhs, 2, nodes=80, n_param=1, solver="newton",
                                 options={"linear_solver": ls})
        sols[ls] = pc.solve(np.zeros(2), [F_D])
        assert sols[ls].success
    assert sols["gmres"].stats["gmres_iterations"] > 0
    # Same Newton iterates up to the GMRES forcing term: same converged orbit to
    # the conditioning of the problem times the residual tolerance.
    np.testing.assert_allclose(sols["gmres"].x, sols["dense"].x, rtol=0, atol=1e-10)
    # A Krylov space too small to converge must fall back to LU, not fail.
    pc._gmres_maxiter = 1
    res = pc.solve(np.zeros(2), [F_D])
    assert res.success and res.stats["gmres_fallbacks"] >= 1
    np.testing.assert_allclose(res.x, sols["dense"].x, rtol=0, atol=1e-10)


def test_chord_steps_reach_the_newton_root():
    # Dense Newton reuses a factorisation for chord steps once a full step has cut the
    # residual 100x: fewer factorisations, and the same root as Newton without them.
    # At tol = 1e-9 the counts are decided far from round-off: plain Newton needs its 7th
    # factorisation to get from 2.7e-5 to 4e-11, the chord steps reach 1.4e-10 from the
    # 6th (at 1e-10 the count would hang on whether 1.4e-10 lands below the tolerance).
    # Both roots at max|r| <= 1e-9 on a Jacobian with ||J^-1|| ~ 0.1: <= 1e-10 apart.
    rhs = duffing()
    out = {}
    for cc in (0.0, 1e-2):
        pc = PeriodicCollocation(rhs, 2, nodes=150, n_param=1,
                                 options={"linear_solver": "dense", "chord_contraction": cc})
        out[cc] = pc.solve(np.zeros(2), [F_D], tol=1e-9)
        assert out[cc].success and out[cc].max_residual <= 1e-9
    plain, chord = out[0.0], out[1e-2]
    assert "chord_steps" not in plain.stats
    assert chord.stats["chord_steps"] >= 1
    assert chord.stats["dense_factorizations"] < plain.stats["dense_factorizations"]
    assert_converged_close(chord.x, plain.x, 1e-10, "chord root")


@pytest.mark.contract
@pytest.mark.skipif(find_compiler() is None, reason="no C compiler on this machine")
def test_newton_kernels_compiled_and_vm_agree():
    # Small dense models run the Newton's f and A in C (kernel cache), others in the VM;
    # both evaluate the same Functions, so the iterations and the orbit agree.
    rhs = duffing()
    res = {}
    for backend in ("c", "vm"):
        pc = PeriodicCollocation(rhs, 2, nodes=60, n_param=1, backend=backend)
        kind = pc._a_blocks_kernel.function.class_name()
        assert kind == ("External" if backend == "c" else "MXFunction")
        res[backend] = pc.solve(np.zeros(2), [F_D])
    assert res["c"].success and res["c"].iterations == res["vm"].iterations
    # The same iteration on two back ends: each Newton step's round-off (the per-step
    # contract, 1e-12 relative of a residual ~1) through ||J^-1|| ~ 0.1.
    assert_converged_close(res["c"].x, res["vm"].x, 1e-13, "compiled Newton")
    # GMRES (large systems) keeps the VM.
    pc = PeriodicCollocation(rhs, 2, nodes=60, n_param=1, backend="c",
                             options={"linear_solver": "gmres"})
    assert pc._a_blocks_kernel.function.class_name() == "MXFunction"


def test_solve_tolerance_per_call_and_reported_residual():
    pc = PeriodicCollocation(duffing(), 2, nodes=60, n_param=1)
    loose = pc.solve(np.zeros(2), [F_D], tol=1e-4)
    full = pc.solve(np.zeros(2), [F_D])
    assert loose.success and full.success
    assert 1e-10 < loose.max_residual <= 1e-4  # stopped early, at the looser level
    assert full.max_residual <= 1e-10 and loose.iterations < full.iterations
    # The reported residuals are the Newton iteration's: the same as residual() at the
    # result, max|r| up to the round-off of D X (|D| ~ N^2), node 0 the same Function.
    for res in (loose, full):
        r = pc.residual(res.x, [F_D])
        assert res.node0_defect == np.max(np.abs(r[0]))
        assert res.max_residual == pytest.approx(np.max(np.abs(r[1:])), rel=0, abs=1e-12)


# --------------------------------------------------------------------------- re-solve
@pytest.mark.parametrize("solver", SOLVERS)
def test_resolve_without_rebuild_and_warm_start(solver):
    pc = PeriodicCollocation(duffing(), 2, nodes=60, n_param=1, solver=solver)
    nlp = pc.nlpsol
    first = pc.solve(np.zeros(2), [F_D])
    assert first.success and first.iterations >= 4  # cold start needs several steps
    # Continuation step in p: warm start from the neighbouring orbit.
    second = pc.solve(first.x, [F_D + 0.05])
    assert second.success
    assert second.iterations <= 3  # quadratic convergence from an O(0.05) guess
    assert np.max(np.abs(second.x - first.x)) > 1e-3  # p really changed the orbit
    # Warm start at the solution itself: nothing (Newton) or one step (IPOPT) to do.
    third = pc.solve(second.x, [F_D + 0.05])
    assert third.success and third.iterations <= 1
    assert pc.n_builds == 1
    assert pc.nlpsol is nlp  # the same casadi solver object (None for Newton)
    assert (nlp is None) == (solver == "newton")


def test_ipopt_and_newton_agree():
    rhs = duffing()
    out = [PeriodicCollocation(rhs, 2, nodes=60, n_param=1, solver=s).solve(np.zeros(2), [F_D])
           for s in SOLVERS]
    # Both solve the same square system to max|r| <= 1e-10.
    np.testing.assert_allclose(out[0].x, out[1].x, rtol=0, atol=1e-10)


# --------------------------------------------------------------------------- failures
@pytest.mark.parametrize("solver", SOLVERS)
def test_iteration_limit_reports_failure(solver):
    pc = PeriodicCollocation(duffing(), 2, nodes=40, n_param=1, solver=solver,
                             options={"max_iter": 1})
    res = pc.solve(np.zeros(2), [F_D])
    assert not res.success
    assert res.status == "Maximum_Iterations_Exceeded"
    assert res.iterations == 1
    assert res.max_residual > 1e-6


@pytest.mark.parametrize("solver", SOLVERS)
def test_nan_guess_reports_failure(solver):
    pc = PeriodicCollocation(duffing(), 2, nodes=20, n_param=1, solver=solver)
    guess = np.zeros((21, 2))
    guess[5, 1] = np.nan
    res = pc.solve(guess, [F_D])
    assert not res.success and res.status == "Invalid_Guess" and res.iterations == 0
    res = pc.solve(np.zeros(2), [np.nan])
    assert not res.success and res.status == "Invalid_Guess"


@pytest.mark.parametrize("solver", SOLVERS)
def test_no_periodic_orbit_reports_failure(solver):
    # x' = 1 + x^2 + 0.1 cos(nu) > 0.9: x(2 pi) > x(0) always, no periodic orbit exists.
    x = ca.SX.sym("x", 1)
    nu = ca.SX.sym("nu")
    rhs = ca.Function("riccati", [x, nu, ca.SX.sym("p", 0)], [1 + x**2 + 0.1 * ca.cos(nu)])
    pc = PeriodicCollocation(rhs, 1, nodes=20, solver=solver, options={"max_iter": 30})
    res = pc.solve(np.zeros(1))
    assert not res.success
    assert isinstance(res.status, str) and res.status


@pytest.mark.parametrize("solver", SOLVERS)
def test_nan_from_model_reports_failure(solver):
    # sqrt of a negative state: the model itself returns NaN at the guess.
    x = ca.SX.sym("x", 1)
    nu = ca.SX.sym("nu")
    rhs = ca.Function("bad", [x, nu, ca.SX.sym("p", 0)], [ca.sqrt(x) - 1 + 0.1 * ca.cos(nu)])
    pc = PeriodicCollocation(rhs, 1, nodes=10, solver=solver)
    res = pc.solve(-np.ones(1))
    assert not res.success and isinstance(res.status, str)


def test_bad_inputs_raise_clear_errors():
    rhs = duffing()
    with pytest.raises(ValueError, match="nx"):
        PeriodicCollocation(rhs, 3, nodes=10, n_param=1)
    with pytest.raises(ValueError, match="n_param"):
        PeriodicCollocation(rhs, 2, nodes=10, n_param=2)
    with pytest.raises(ValueError, match="solver"):
        PeriodicCollocation(rhs, 2, nodes=10, n_param=1, solver="snopt")
    with pytest.raises(ValueError, match="unknown Newton options"):
        PeriodicCollocation(rhs, 2, nodes=10, n_param=1, solver="newton",
                            options={"max_iterations": 3})
    pc = PeriodicCollocation(rhs, 2, nodes=10, n_param=1, solver="newton")
    with pytest.raises(ValueError, match="shape"):
        pc.solve(np.zeros((10, 2)), [1.0])
    with pytest.raises(ValueError, match="parameters"):
        pc.solve(np.zeros(2), [1.0, 2.0])
