import pytest

from sostiae_jax import as_plant
from sostiae_jax.rules import half_rule, simc_pi


def test_half_rule_matches_skogestads_examples():
    # Skogestad (2003): 1/((s+1)(0.2s+1)) -> T = 1.1, theta = 0.1
    model = half_rule(as_plant("1/((s+1)*(0.2*s+1))"))
    assert model.time_constant == pytest.approx(1.1)
    assert model.delay == pytest.approx(0.1)
    # an inverse-response zero adds its time constant to the delay
    model = half_rule(as_plant("(1-0.5*s)/((2*s+1)*(s+1))", delay=0.3))
    assert model.time_constant == pytest.approx(2.5)
    assert model.delay == pytest.approx(0.3 + 0.5 + 0.5)
    integrating = half_rule(as_plant("2/(s*(s+1)^2)"))
    assert integrating.integrating and integrating.gain == pytest.approx(2.0)
    assert integrating.delay == pytest.approx(2.0)


def test_simc_pi_textbook_values():
    # e^{-s}/(s+1), tau_c = theta = 1: Kc = 1/(1+1) = 0.5, tau_I = min(1, 8) = 1
    assert simc_pi(as_plant("exp(-s)/(s+1)")) == pytest.approx((0.5, 0.5))
    # integrating e^{-s}/s, tau_c = 1: Kc = 1/(1*2), tau_I = 8
    assert simc_pi(as_plant("exp(-s)/s")) == pytest.approx((0.5, 0.5 / 8))


@pytest.mark.parametrize("text", ["1/(s^2+0.2*s+1)", "1/(s-1)", "(s+2)/(s+1)^2"])
def test_half_rule_refuses_what_it_does_not_cover(text):
    with pytest.raises(ValueError, match="half rule"):
        half_rule(as_plant(text))
