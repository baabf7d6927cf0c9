import math

import pytest

from cbf_marl import CBFParams, InvalidArgumentError


def test_fields_and_brake_gain():
    p = CBFParams(gamma=2.0, t_c=0.025, r_s=0.5, mass=2.0)
    assert p.brake_gain == pytest.approx(2.0 * (2.0 + 40.0))
    assert p.replace(gamma=5.0).gamma == 5.0


@pytest.mark.parametrize("field", ["gamma", "t_c", "r_s", "mass"])
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, "x", None])
def test_rejects_non_positive_or_non_finite(field, bad):
    kwargs = {"gamma": 1.0, "t_c": 0.1, "r_s": 0.2, "mass": 1.0, field: bad}
    with pytest.raises(InvalidArgumentError, match=f"CBFParams.{field}"):
        CBFParams(**kwargs)


def test_frozen():
    p = CBFParams(1.0, 0.1, 0.2)
    with pytest.raises(AttributeError):
        p.gamma = 3.0  # type: ignore[misc]
