"""Capture plans, tested by listing their steps."""

import pytest

from rig_driver import plan as plans
from rig_driver.registers import FlashQuantity


def test_measurement_is_four_loops_over_every_light():
    plan = plans.measurement(range(151))
    assert len(plan.steps) == 604
    assert [s.index for s in plan.steps] == list(range(604))
    loops = [(s.flash_quantity, s.iso) for s in plan.steps[::151]]
    assert loops == [(FlashQuantity.FQ2, 50), (FlashQuantity.FQ1, 50), (FlashQuantity.FQ0, 50),
                     (FlashQuantity.FQ0, 400)]
    assert [s.light for s in plan.steps[:151]] == list(range(151))
    assert all(s.flash for s in plan.steps)
    assert len({s.key for s in plan.steps}) == 604  # every step has its own file-safe name


def test_subset_of_lights_and_round_trip():
    plan = plans.measurement([3, 7, 11])
    assert [(s.loop, s.light) for s in plan.steps][:4] == [(0, 3), (0, 7), (0, 11), (1, 3)]
    assert plans.Plan.from_json(plan.to_json()) == plan


@pytest.mark.parametrize("lights, match", [([], "at least one"), ([1, 1], "repeat")])
def test_bad_light_lists(lights, match):
    with pytest.raises(ValueError, match=match):
        plans.measurement(lights)


def test_calibration_plans_have_no_flash():
    board = plans.led_board()
    series = plans.exposure_series()
    assert all(not s.flash and s.kind == "led-board" for s in board.steps)
    assert [s.exposure_us for s in series.steps] == [250 * 2**k for k in range(8)]
    assert all(s.kind == "exposure-series" for s in series.steps)
