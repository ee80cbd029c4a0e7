"""The Driver's clips keep both cars in the picture (the camera widens when the other one pulls away)."""

import pytest

from torchpref.envs.driver import _camera


@pytest.mark.parametrize("other_y", [-0.5, 0.1, 0.6, 1.4, 3.0])
def test_both_cars_are_in_view(other_y):
    half_h, robot_y = 0.75, 0.2
    cy, zoom = _camera(robot_y, other_y, half_h)
    for y in (robot_y, other_y):
        assert cy - half_h * zoom < y < cy + half_h * zoom


def test_the_usual_view_is_kept_while_the_other_car_is_near():
    assert _camera(0.0, 0.3, 0.75) == (pytest.approx(0.3), 1.0)  # the robot low in the picture, no zoom
