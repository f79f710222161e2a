"""The per-reading memberships and the set algebra (docs/MODEL.md, "One reading" and "Many readings")."""

import math

import numpy as np
import pytest
from wsn_common.errors import ConfigError

from wsn_common.config import SensorModelConfig
from ccd_server.mapping.fuzzy_model import (
    UNKNOWN_INDETERMINATE, UNKNOWN_SAFE, UNKNOWN_UNSAFE, angular_modulation, derive_sets,
    dombi_union, f_empty, f_occupied, f_radial, from_transformed, reading_memberships,
    to_transformed,
)

K_E, K_O, DR = 0.15, 0.25, 0.05
R = 0.2  # echo range used below, metres


class TestEmpty:
    def test_every_piece(self):
        # rho:        0     front  band start   mid-band   echo   behind  far behind
        rho = np.array([0.0, 0.10, R - DR, R - DR / 2, R, R + 0.01, 1.0])
        want = np.array([K_E, K_E, K_E, K_E * 0.25, 0.0, 0.0, 0.0])
        np.testing.assert_allclose(f_empty(rho, R, K_E, DR), want, atol=1e-15)

    def test_continuous_into_band_and_zero_just_before_echo(self):
        assert f_empty(R - DR - 1e-12, R, K_E, DR) == pytest.approx(K_E)
        assert f_empty(R - 1e-9, R, K_E, DR) == pytest.approx(0.0, abs=1e-12)

    def test_nothing_behind_the_echo(self):
        # the paper prints k_E for rho >= r: a typo, space behind an echo is unseen
        rho = np.linspace(R, R + 1.0, 50)
        assert np.all(f_empty(rho, R, K_E, DR) == 0.0)


class TestOccupied:
    def test_every_piece(self):
        # rho:        front  band start  mid-in   echo   mid-out     band end   behind
        rho = np.array([0.10, R - DR, R - DR / 2, R, R + DR / 2, R + DR, R + 0.2])
        want = np.array([0.0, 0.0, K_O * 0.75, K_O, K_O * 0.75, 0.0, 0.0])
        np.testing.assert_allclose(f_occupied(rho, R, K_O, DR), want, atol=1e-15)

    def test_band_end_is_open(self):
        assert f_occupied(R + DR - 1e-9, R, K_O, DR) == pytest.approx(0.0, abs=1e-6)
        assert f_occupied(R + DR, R, K_O, DR) == 0.0


class TestModulation:
    def test_radial(self):
        d_v = 1.2
        assert f_radial(d_v, d_v) == pytest.approx(0.5)
        assert f_radial(0.0, d_v) == pytest.approx((1.0 + math.tanh(2 * d_v)) / 2)
        assert f_radial(10.0, d_v) == pytest.approx(0.0, abs=1e-12)
        assert np.all(np.diff(f_radial(np.linspace(0, 3, 30), d_v)) < 0)  # confidence falls

    def test_angular(self):
        half = math.pi / 4
        got = angular_modulation(np.array([0.0, half / 2, -half / 2, half, half + 1e-3, -math.pi]), half)
        np.testing.assert_allclose(got, [1.0, 0.75, 0.75, 0.0, 0.0, 0.0], atol=1e-15)


class TestReading:
    model = SensorModelConfig(k_e=K_E, k_o=K_O, delta_r_m=DR, d_v_m=1.2, max_range_m=0.3)

    def test_echo_is_product_with_radial(self):
        rho = np.array([0.05, R - DR / 2, R, R + DR / 2])
        e, o = reading_memberships(rho, np.zeros(4), R, self.model)
        fr = f_radial(rho, 1.2)
        np.testing.assert_allclose(e, f_empty(rho, R, K_E, DR) * fr)
        np.testing.assert_allclose(o, f_occupied(rho, R, K_O, DR) * fr)
        assert o[0] == 0.0 and e[2] == 0.0 and e[3] == 0.0

    def test_no_echo_gives_no_occupied_and_empty_up_to_max_range(self):
        rho = np.linspace(0.0, 0.35, 36)
        e, o = reading_memberships(rho, np.zeros_like(rho), math.nan, self.model)
        assert np.all(o == 0.0)
        np.testing.assert_allclose(e, f_empty(rho, 0.3, K_E, DR) * f_radial(rho, 1.2))
        assert np.all(e[rho >= 0.3] == 0.0) and np.all(e[rho < 0.25] > 0.14)

    def test_angular_modulation_when_enabled(self):
        model = self.model.model_copy(update={"angular_modulation": True, "aperture_deg": 90.0})
        half = math.pi / 4
        rho = np.full(3, 0.1)
        e, _ = reading_memberships(rho, np.array([0.0, half / 2, half]), R, model)
        np.testing.assert_allclose(e, K_E * f_radial(0.1, 1.2) * np.array([1.0, 0.75, 0.0]))
        e2, _ = reading_memberships(rho, np.array([0.0, half / 2, half]), R, model,
                                    half_aperture_rad=half / 2)
        np.testing.assert_allclose(e2, K_E * f_radial(0.1, 1.2) * np.array([1.0, 0.0, 0.0]))


class TestUnions:
    @pytest.mark.parametrize("union", ["dombi", "algebraic_sum", "max"])
    @pytest.mark.parametrize("lam", [0.5, 1.0, 3.0])
    def test_transform_round_trip(self, union, lam):
        mu = np.array([0.0, 1e-6, 0.1, 0.15, 0.25, 0.9])
        np.testing.assert_allclose(from_transformed(to_transformed(mu, union, lam), union, lam), mu,
                                   rtol=1e-12, atol=1e-15)

    @pytest.mark.parametrize("lam", [0.5, 1.0, 2.0, 7.0])
    def test_dombi_closed_form_equals_transformed_sum(self, lam):
        a = np.array([0.0, 0.1, 0.15, 0.25, 0.6])
        b = np.array([0.2, 0.0, 0.15, 0.05, 0.3])
        via_t = from_transformed(to_transformed(a, "dombi", lam) + to_transformed(b, "dombi", lam), "dombi", lam)
        np.testing.assert_allclose(dombi_union(a, b, lam), via_t, rtol=1e-12)
        assert dombi_union(0.3, 0.0, lam) == pytest.approx(0.3)  # 0 is the identity

    @pytest.mark.parametrize("lam", [0.5, 1.0, 2.0])
    @pytest.mark.parametrize("n", [1, 2, 5, 20])
    def test_dombi_n_equal_readings(self, lam, n):
        mu = 0.15
        want = 1.0 / (1.0 + (1.0 / mu - 1.0) * n ** (-1.0 / lam))
        acc = mu
        for _ in range(n - 1):
            acc = dombi_union(acc, mu, lam)
        assert acc == pytest.approx(want, rel=1e-12)
        t = to_transformed(np.full(n, mu), "dombi", lam).sum()
        assert from_transformed(t, "dombi", lam) == pytest.approx(want, rel=1e-12)

    def test_many_weak_readings_add_up_but_max_does_not(self):
        t = to_transformed(np.full(20, K_E), "dombi", 1.0).sum()
        assert from_transformed(t, "dombi", 1.0) > 0.75
        assert from_transformed(np.max(np.full(20, K_E)), "max") == K_E

    def test_algebraic_sum(self):
        t = to_transformed(0.2, "algebraic_sum") + to_transformed(0.5, "algebraic_sum")
        assert from_transformed(t, "algebraic_sum") == pytest.approx(1 - 0.8 * 0.5)

    def test_unknown_union(self):
        with pytest.raises(ConfigError):
            to_transformed(0.1, "min")


class TestSets:
    def test_no_evidence_is_indeterminate_and_unsafe(self):
        s = derive_sets(np.zeros((2, 2)), np.zeros((2, 2)))
        assert np.all(s.I == UNKNOWN_INDETERMINATE)
        assert np.all(s.S == UNKNOWN_SAFE) and np.all(s.U == UNKNOWN_UNSAFE)
        assert np.all(s.A == 0.0)

    def test_literal_values(self):
        # columns: very empty, empty but seen occupied, ambiguous, occupied
        E = np.array([[0.9, 0.9, 0.5, 0.0]])
        O = np.array([[0.0, 0.6, 0.5, 0.8]])
        s = derive_sets(E, O)
        np.testing.assert_allclose(s.A, [[0.0, 0.6, 0.5, 0.0]])
        np.testing.assert_allclose(s.I, [[0.1, 0.1, 0.5, 0.2]])
        # S = min(E^2, 1-O, 1-A, 1-I)
        np.testing.assert_allclose(s.S, [[0.81, 0.4, 0.25, 0.0]])
        np.testing.assert_allclose(s.U, 1.0 - s.S)
        assert s.S.shape == (1, 4)
