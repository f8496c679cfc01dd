import math

import pytest
import torch

from cac.systems import (
    PVTOL,
    Car,
    CartPole,
    NeuralLander,
    Quadrotor,
    Segway,
    TurtleBot,
    available_systems,
    make_system,
)
from cac.systems.derivatives import batched_jacobian
from cac.systems.neural_lander import FA_COEFFS, FA_FEATURES
from tests.conftest import random_states

G = 9.81


def test_registry_lists_the_seven_systems():
    assert available_systems()[:7] == [
        "car",
        "pvtol",
        "neurallander",
        "quadrotor",
        "turtlebot",
        "segway",
        "cartpole",
    ]


def test_unknown_system_lists_valid_names():
    with pytest.raises(ValueError, match=r"unknown system 'dubins'.*car, pvtol"):
        make_system("dubins")


def test_unknown_constant_is_named():
    with pytest.raises(ValueError, match=r"pvtol has no constant masss.*mass"):
        make_system("pvtol", masss=1.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes(system, dtype):
    x = random_states(system, 7, torch.Generator().manual_seed(0), dtype)
    n, m = system.n, system.m
    assert system.f(x).shape == (7, n) and system.f(x).dtype == dtype
    assert system.B(x).shape == (7, n, m) and system.B(x).dtype == dtype
    assert system.B_perp(x).shape == (7, n, n - m)
    assert system.xdot(x, torch.zeros(7, m, dtype=dtype)).shape == (7, n)
    assert system.x_min.shape == system.x_max.shape == (n,)
    assert system.u_min.shape == system.u_max.shape == (m,)
    assert system.spec.steps == round(system.spec.horizon / system.dt)


def test_xdot_is_f_plus_B_u(system):
    g = torch.Generator().manual_seed(1)
    x = random_states(system, 5, g)
    u = torch.randn(5, system.m, generator=g, dtype=torch.float64)
    expected = system.f(x) + torch.einsum("nij,nj->ni", system.B(x), u)
    torch.testing.assert_close(system.xdot(x, u), expected)


def test_B_perp_is_orthonormal_null_space_of_B_transpose(system):
    x = random_states(system, 9, torch.Generator().manual_seed(2))
    B, Bp = system.B(x), system.B_perp(x)
    eye = torch.eye(system.n - system.m, dtype=x.dtype).expand_as(Bp.mT @ Bp)
    torch.testing.assert_close(Bp.mT @ Bp, eye)
    torch.testing.assert_close(Bp.mT @ B, torch.zeros_like(Bp.mT @ B), atol=1e-12, rtol=0)


def test_B_perp_of_constant_B_spans_the_unactuated_coordinates():
    car = make_system("car")
    Bp = car.B_perp(torch.zeros(3, 4, dtype=torch.float64))
    projector = Bp @ Bp.mT  # projector onto span(B⊥) = span(e_px, e_py)
    expected = torch.diag(torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(projector, expected.expand_as(projector))


def _fd_jacobian(fn, x, eps=1e-6):
    """Central finite differences of a batched fn, one input coordinate at a time (test only)."""
    cols = []
    for i in range(x.shape[1]):
        dx = torch.zeros_like(x)
        dx[:, i] = eps
        cols.append((fn(x + dx) - fn(x - dx)) / (2 * eps))
    return torch.stack(cols, dim=-1)


def test_jacobians_match_finite_differences(system):
    x = random_states(system, 6, torch.Generator().manual_seed(3))
    torch.testing.assert_close(batched_jacobian(system.f, x), _fd_jacobian(system.f, x))
    torch.testing.assert_close(batched_jacobian(system.B, x), _fd_jacobian(system.B, x))


def test_car_equations():
    car = make_system("car")
    x = torch.tensor([[1.0, 2.0, math.pi / 3, 1.5]], dtype=torch.float64)
    expected = torch.tensor([[0.75, 1.5 * math.sqrt(3) / 2, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(car.f(x), expected)
    torch.testing.assert_close(
        car.B(x)[0], torch.tensor([[0, 0], [0, 0], [1, 0], [0, 1]], dtype=torch.float64)
    )


def test_pvtol_equations():
    p = make_system("pvtol")
    m, J, arm = 0.486, 0.00383, 0.25
    px, pz, phi, vx, vz, dphi = 0.3, 2.0, 0.4, 0.7, -0.2, 0.5
    x = torch.tensor([[px, pz, phi, vx, vz, dphi]], dtype=torch.float64)
    c, s = math.cos(phi), math.sin(phi)
    expected = [vx * c - vz * s, vx * s + vz * c, dphi, vz * dphi - G * s, -vx * dphi - G * c, 0]
    torch.testing.assert_close(p.f(x)[0], torch.tensor(expected, dtype=torch.float64))
    B = torch.zeros(6, 2, dtype=torch.float64)
    B[4] = torch.tensor([1 / m, 1 / m])
    B[5] = torch.tensor([arm / J, -arm / J])
    torch.testing.assert_close(p.B(x)[0], B)
    # Hover: thrust mg/2 per rotor balances gravity at φ = 0 with zero velocity.
    hover = torch.tensor([[0.0, 2.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    u = torch.full((1, 2), m * G / 2, dtype=torch.float64)
    torch.testing.assert_close(p.xdot(hover, u), torch.zeros(1, 6, dtype=torch.float64))
    torch.testing.assert_close(p.u_min, torch.tensor([m * G / 2 - 1] * 2))


def _fa_by_hand(z, vx, vy, vz):
    phi = [
        1,
        math.exp(-z / 0.25),
        z,
        vx,
        vy,
        vz,
        vx * vx,
        vy * vy,
        vz * vz,
        vx * vy,
        vx * vz,
        vy * vz,
    ]
    # FA_FEATURES names these features; read as formulas, the names give the same numbers.
    scope = {"exp": math.exp, "z": z, "v_x": vx, "v_y": vy, "v_z": vz}
    named = [
        eval(name.replace("^", "**").replace(" ", "*"), {"__builtins__": {}}, scope)
        for name in FA_FEATURES
    ]
    assert named == pytest.approx(phi)
    return [sum(p * row[axis] for p, row in zip(phi, FA_COEFFS, strict=True)) for axis in range(3)]


def test_neural_lander_surrogate_coefficients():
    nl = make_system("neurallander")
    x0 = torch.zeros(1, 6, dtype=torch.float64)
    # At z = 0, v = 0 only the constant and ground-effect features are non-zero.
    expected = [12.93 - 4.70, 1.64 + 0.33, 0.13 + 19.77]
    torch.testing.assert_close(nl.aero_force(x0)[0], torch.tensor(expected, dtype=torch.float64))
    z, v = 0.8, (0.5, -0.3, 0.2)
    x = torch.tensor([[1.0, -1.0, z, *v]], dtype=torch.float64)
    fa = torch.tensor(_fa_by_hand(z, *v), dtype=torch.float64)
    torch.testing.assert_close(nl.aero_force(x)[0], fa)
    accel = fa / 1.47 - torch.tensor([0, 0, G], dtype=torch.float64)
    torch.testing.assert_close(nl.f(x)[0], torch.cat((torch.tensor(v, dtype=torch.float64), accel)))
    torch.testing.assert_close(
        nl.B(x)[0], torch.cat((torch.zeros(3, 3), torch.eye(3))).to(torch.float64)
    )
    # u_base cancels gravity and F_a at x*₀; the reference's sinusoid is added on top.
    torch.testing.assert_close(
        nl.reference_base(x)[0], torch.tensor([0, 0, G], dtype=torch.float64) - fa / 1.47
    )
    assert make_system("neurallander", fa_gain=0.0).aero_force(x).abs().max() == 0


def test_quadrotor_equations():
    q = make_system("quadrotor")
    ft, tx, ty = 11.0, 0.2, -0.3
    x = torch.tensor([[1, 2, 3, 0.1, -0.2, 0.3, ft, tx, ty, 0.5]], dtype=torch.float64)
    accel = [
        -ft * math.sin(ty),
        ft * math.cos(ty) * math.sin(tx),
        G - ft * math.cos(ty) * math.cos(tx),
    ]
    expected = torch.tensor([0.1, -0.2, 0.3, *accel, 0, 0, 0, 0], dtype=torch.float64)
    torch.testing.assert_close(q.f(x)[0], expected)
    torch.testing.assert_close(
        q.B(x)[0], torch.cat((torch.zeros(6, 4), torch.eye(4))).to(torch.float64)
    )
    hover = torch.tensor([[0, 0, 0, 0, 0, 0, G, 0, 0, 0]], dtype=torch.float64)
    torch.testing.assert_close(q.f(hover), torch.zeros(1, 10, dtype=torch.float64))


def test_turtlebot_equations():
    tb = make_system("turtlebot")
    theta = 0.7
    x = torch.tensor([[-1.0, 0.5, theta]], dtype=torch.float64)
    c1, c2, c3 = 0.9061, 0.8831, 0.8548
    B = [[c1 * math.cos(theta), 0], [c2 * math.sin(theta), 0], [0, c3]]
    torch.testing.assert_close(tb.B(x)[0], torch.tensor(B, dtype=torch.float64))
    torch.testing.assert_close(tb.f(x), torch.zeros(1, 3, dtype=torch.float64))


def test_segway_equations():
    seg = make_system("segway")
    p, theta, v, omega = 0.5, 0.3, -0.4, 1.2
    x = torch.tensor([[p, theta, v, omega]], dtype=torch.float64)
    c, s = math.cos(theta), math.sin(theta)
    v_dot = (c * (9.8 * s + 11.5 * v) + 68.4 * v - 1.2 * omega**2 * s) / (c - 24.7)
    omega_dot = (-58.8 * v * c - 243.5 * v - s * (208.3 + omega**2 * c)) / (c**2 - 24.7)
    expected = torch.tensor([[v, omega, v_dot, omega_dot]], dtype=torch.float64)
    torch.testing.assert_close(seg.f(x), expected)
    b = [0.0, 0.0, (-1.8 * c - 10.9) / (c - 24.7), (9.3 * c + 38.6) / (c**2 - 24.7)]
    torch.testing.assert_close(seg.B(x)[0], torch.tensor(b, dtype=torch.float64)[:, None])
    # At θ = 0: B = [0, 0, 12.7/23.7, −47.9/23.7]ᵀ, and upright rest is an equilibrium.
    rest = torch.zeros(1, 4, dtype=torch.float64)
    b0 = torch.tensor([0, 0, 12.7 / 23.7, -47.9 / 23.7], dtype=torch.float64)
    torch.testing.assert_close(seg.B(rest)[0, :, 0], b0)
    torch.testing.assert_close(seg.f(rest), rest)


def test_cartpole_equations():
    cp = make_system("cartpole")
    theta, v, omega = 0.4, 0.2, -0.7
    x = torch.tensor([[1.0, theta, v, omega]], dtype=torch.float64)
    c, s = math.cos(theta), math.sin(theta)
    d = 1 + s**2  # m_c + m_p sin²θ with m_c = m_p = 1
    v_dot = s * (omega**2 - G * c) / d
    omega_dot = (omega**2 * c * s - 2 * G * s) / d
    expected = torch.tensor([[v, omega, v_dot, omega_dot]], dtype=torch.float64)
    torch.testing.assert_close(cp.f(x), expected)
    torch.testing.assert_close(
        cp.B(x)[0], torch.tensor([[0.0], [0.0], [1 / d], [c / d]], dtype=torch.float64)
    )
    rest = torch.zeros(1, 4, dtype=torch.float64)
    torch.testing.assert_close(cp.f(rest), rest)
    # l and the masses enter where SPEC §13.4 puts them.
    heavy = make_system("cartpole", cart_mass=2.0, pole_mass=0.5, length=2.0)
    d = 2 + 0.5 * s**2
    omega_dot = (0.5 * 2 * omega**2 * c * s - 2.5 * G * s) / (2 * d)
    torch.testing.assert_close(heavy.f(x)[0, CartPole.OMEGA].item(), omega_dot)
    torch.testing.assert_close(heavy.B(x)[0, CartPole.OMEGA, 0].item(), c / (2 * d))


@pytest.mark.parametrize("name", ["segway", "cartpole"])
def test_regulation_reference_is_the_rest_state(name):
    """x* ≡ 0 and u* ≡ 0: X₀ is the origin, u* has no sinusoid, and f(0) = 0 keeps x* there."""
    from cac.sim.references import sample_references

    system = make_system(name)
    refs = sample_references(system, 4, torch.Generator().manual_seed(0))
    assert torch.all(refs.x == 0) and torch.all(refs.u == 0)
    assert torch.all(refs.length == system.spec.steps)
    assert system.spec.steps == {"segway": 200, "cartpole": 333}[name]


def _response(system, x, j, amount):
    """ẋ(x, u₀ + amount·e_j) − ẋ(x, u₀) with u₀ the middle of U."""
    u0 = ((system.u_min + system.u_max) / 2).to(x.dtype).expand(x.shape[0], -1)
    du = torch.zeros_like(u0)
    du[:, j] = amount
    return (system.xdot(x, u0 + du) - system.xdot(x, u0))[0]


@pytest.mark.parametrize(
    ("name", "x", "control", "coordinate", "sign"),
    [
        ("car", [0, 0, 0, 1.5], Car.OMEGA, Car.THETA, 1),
        ("car", [0, 0, 0, 1.5], Car.ACC, Car.V, 1),
        ("pvtol", [0, 2, 0, 0, 0, 0], PVTOL.U1, PVTOL.VZ, 1),
        ("pvtol", [0, 2, 0, 0, 0, 0], PVTOL.U1, PVTOL.PHI_DOT, 1),
        ("pvtol", [0, 2, 0, 0, 0, 0], PVTOL.U2, PVTOL.PHI_DOT, -1),
        ("neurallander", [0, 0, 1, 0, 0, 0], NeuralLander.AZ, NeuralLander.VZ, 1),
        ("neurallander", [0, 0, 1, 0, 0, 0], NeuralLander.AX, NeuralLander.VX, 1),
        ("quadrotor", [0, 0, 0, 0, 0, 0, G, 0, 0, 0], Quadrotor.THRUST_RATE, Quadrotor.THRUST, 1),
        ("quadrotor", [0, 0, 0, 0, 0, 0, G, 0, 0, 0], Quadrotor.ROLL_RATE, Quadrotor.THETA_X, 1),
        ("turtlebot", [-1, 0, 0], TurtleBot.V, TurtleBot.PX, 1),
        ("turtlebot", [-1, 0, math.pi / 2], TurtleBot.V, TurtleBot.PY, 1),
        ("turtlebot", [-1, 0, math.pi], TurtleBot.V, TurtleBot.PX, -1),
        ("turtlebot", [-1, 0, 1.0], TurtleBot.OMEGA, TurtleBot.THETA, 1),
        ("segway", [0, 0, 0, 0], Segway.U, Segway.V, 1),
        ("segway", [0, 0, 0, 0], Segway.U, Segway.OMEGA, -1),
        ("cartpole", [0, 0, 0, 0], CartPole.FORCE, CartPole.V, 1),
        ("cartpole", [0, 0, 0, 0], CartPole.FORCE, CartPole.OMEGA, 1),
    ],
)
def test_sign_of_control_response(name, x, control, coordinate, sign):
    system = make_system(name)
    response = _response(system, torch.tensor([x], dtype=torch.float64), control, 0.1)
    assert sign * response[coordinate] > 0
    # One PVTOL rotor moves v_z and φ̇; the one Segway and CartPole input moves v and ω.
    coupled = {
        "pvtol": {PVTOL.VZ, PVTOL.PHI_DOT},
        "segway": {Segway.V, Segway.OMEGA},
        "cartpole": {CartPole.V, CartPole.OMEGA},
    }
    others = [i for i in range(system.n) if i not in coupled.get(name, {coordinate})]
    assert torch.all(response[others].abs() < 1e-12)


def test_quadrotor_thrust_and_pitch_couple_into_velocity():
    q = make_system("quadrotor")
    pitched = torch.tensor([[0, 0, 0, 0, 0, 0, G, 0, 0.2, 0]], dtype=torch.float64)
    assert q.f(pitched)[0, Quadrotor.VX] < 0  # positive pitch tilts the thrust towards −x
    more_thrust = torch.tensor([[0, 0, 0, 0, 0, 0, 1.2 * G, 0, 0, 0]], dtype=torch.float64)
    assert q.f(more_thrust)[0, Quadrotor.VZ] < 0  # z points down: more thrust climbs


def test_state_error_wraps_turtlebot_heading():
    tb = make_system("turtlebot")
    x = torch.tensor([[0.0, 0.0, 0.1]])
    x_ref = torch.tensor([[0.0, 0.0, 2 * math.pi - 0.1]])
    torch.testing.assert_close(tb.state_error(x, x_ref), torch.tensor([[0.0, 0.0, 0.2]]))
    torch.testing.assert_close(
        tb.wrap(torch.tensor([[0.0, 0.0, -0.5]]))[0, 2], torch.tensor(2 * math.pi - 0.5)
    )
    car = make_system("car")  # angles of other systems are not wrapped
    e = car.state_error(torch.tensor([[0, 0, 3.0, 1]]), torch.tensor([[0, 0, -3.0, 1]]))
    assert e[0, 2] == pytest.approx(6.0)
