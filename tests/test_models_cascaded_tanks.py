"""nlid.models.cascaded_tanks: equations, data-derived starting values, multi-start, errors."""

from __future__ import annotations

import numpy as np
import pytest

import nlid
from nlid.models import cascaded_tanks, estimate_cascaded_tanks
from nlid.models._cascaded_tanks import _EPS, H_REF

TRUE = {"k1": 0.08, "k2": 0.05, "k3": 0.2, "a1": 0.5, "a2": 0.7, "u0": 0.5, "c": 0.3,
        "h1max": 50.0, "ymax": 50.0}


def tanks_data(y, u) -> nlid.IOData:
    return nlid.IOData(y, u, Ts=4.0, input_names="Pump voltage", output_names="Tank 2 level")


def steady_level(q: float, k: float, a: float) -> float:
    """Solves k ((h + ε)^a − ε^a) / H_REF^a = q for h (the model's discharge law)."""
    return (q / k * H_REF**a + _EPS**a) ** (1 / a) - _EPS


def test_discharge_law_steady_state_closed_form():
    # Constant pump voltage, no overflow, no sensor saturation: at steady state both outflows
    # equal the inflow k2 (u − u0); started there, the levels stay and y = x2 + c.
    m = cascaded_tanks().with_parameters(**TRUE)
    q = TRUE["k2"] * (4.0 - TRUE["u0"])
    x1 = steady_level(q, TRUE["k1"], TRUE["a1"])
    x2 = steady_level(q, TRUE["k3"], TRUE["a2"])
    d = tanks_data(np.zeros(200), np.full(200, 4.0))
    res, xs = m.simulate(d, x0=[x1, x2], return_states=True)
    np.testing.assert_allclose(xs[0], np.tile([x1, x2], (200, 1)), atol=1e-6)
    np.testing.assert_allclose(res.y[:, 0], x2 + TRUE["c"], atol=1e-6)


def test_sensor_saturates_smoothly_at_ten_volts():
    m = cascaded_tanks().with_parameters(**(TRUE | {"k3": 0.02}))  # a lower tank far above 10 V
    d = tanks_data(np.zeros(300), np.full(300, 8.0))
    y = m.simulate(d, x0=[10.0, 30.0]).y[:, 0]
    assert np.all(y <= 10.0) and np.all(y > 9.9)


def test_starting_values_follow_the_steady_state_relations():
    rng = np.random.default_rng(0)
    u = 3.0 + rng.uniform(-1, 1, 400)
    y = 4.0 + 0.5 * rng.standard_normal(400)
    d = tanks_data(y, u)
    m = cascaded_tanks(d, exponent=1.0, outlet_fraction=0.5)
    p = {k: float(v) for k, v in m.parameter_values.items()}
    c = 0.5 * y.min()
    assert p["c"] == pytest.approx(c)
    # k (h̄ / H_REF)^a = k2 ū with h̄ = ȳ − c and a = 1, for both tanks.
    k = 0.05 * u.mean() * H_REF / (y.mean() - c)
    assert p["k1"] == pytest.approx(k) and p["k3"] == pytest.approx(k)
    assert p["a1"] == p["a2"] == 1.0 and p["ymax"] == pytest.approx(y.max())
    # The upper weir sits at the steady upper level for the largest input.
    assert p["h1max"] == pytest.approx(H_REF * 0.05 * u.max() / k)
    assert m.initial_state_values(1)[0, 1] == pytest.approx(y[0] - c)
    assert m.parameter("ysat").fixed and float(m.parameter("ysat").value) == 10.0


def test_bad_arguments():
    d = nlid.IOData(np.ones(10), np.ones(10), Ts=4.0)
    with pytest.raises(ValueError, match="exponent"):
        cascaded_tanks(exponent=2.0)
    with pytest.raises(ValueError, match="outlet_fraction"):
        cascaded_tanks(d, outlet_fraction=1.0)
    with pytest.raises(TypeError, match="IOData"):
        cascaded_tanks(np.ones(10))
    with pytest.raises(ValueError, match="one input"):
        cascaded_tanks(nlid.IOData(np.ones(10), np.ones((10, 2)), Ts=4.0))
    with pytest.raises(ValueError, match="positive mean input"):
        cascaded_tanks(nlid.IOData(np.ones(10), -np.ones(10), Ts=4.0))


@pytest.mark.slow
def test_multi_start_recovers_a_known_tank_system():
    # Simulated data from known values (upper weir active at the input peaks); the multi-start
    # picks the lowest training cost and reaches the noise level (about 20 s).
    rng = np.random.default_rng(1)
    u = np.repeat(rng.uniform(2.0, 7.0, 25), 20)
    truth = TRUE | {"h1max": 12.0, "k5": 0.6, "ymax": 12.0}
    m0 = cascaded_tanks().with_parameters(**truth)
    d0 = tanks_data(np.zeros(u.size), u)
    y = m0.simulate(d0, x0=[5.0, 3.0]).y[:, 0] + 0.01 * rng.standard_normal(u.size)
    m, table = estimate_cascaded_tanks(tanks_data(y, u), max_iter=60)
    assert sum(r["selected"] for r in table) == 1
    assert m.report.mse == pytest.approx(min(r["cost"] for r in table))
    assert np.sqrt(m.report.mse) < 0.02
