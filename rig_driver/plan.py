"""Capture plans: a measurement is a list of steps, run by :mod:`rig_driver.engine`.

A plan is data, so it can be listed, tested, journalled and resumed. Each step is one
trigger of the dome: select light, flash quantity, ISO and exposure, arm, fire (or
expose without flash), collect every camera's frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

from rig_driver.registers import FlashQuantity

# The four HDR exposure loops of a measurement: (flash quantity, ISO), brightest first.
EXPOSURE_LOOPS: tuple[tuple[FlashQuantity, int], ...] = (
    (FlashQuantity.FQ2, 50),
    (FlashQuantity.FQ1, 50),
    (FlashQuantity.FQ0, 50),
    (FlashQuantity.FQ0, 400),
)
KINDS = ("flash", "led-board", "exposure-series")


@dataclass(frozen=True)
class Step:
    index: int
    kind: str  # one of KINDS
    loop: int  # exposure loop (flash steps), or series index
    light: int
    flash_quantity: FlashQuantity
    iso: int
    exposure_us: int

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown step kind {self.kind!r}; valid: {', '.join(KINDS)}")

    @property
    def flash(self) -> bool:
        return self.kind == "flash"

    @property
    def key(self) -> str:
        """A stable, file-system-safe name: the same step always gets the same name."""
        if self.kind == "flash":
            return f"{self.index:05d}-loop{self.loop}-fq{int(self.flash_quantity)}-iso{self.iso}-l{self.light:03d}"
        return f"{self.index:05d}-{self.kind}-{self.exposure_us}us-iso{self.iso}"

    def to_json(self) -> dict:
        data = asdict(self)
        data["flash_quantity"] = int(self.flash_quantity)
        data["key"] = self.key
        return data

    @classmethod
    def from_json(cls, data: dict) -> Step:
        return cls(int(data["index"]), data["kind"], int(data["loop"]), int(data["light"]),
                   FlashQuantity(int(data["flash_quantity"])), int(data["iso"]), int(data["exposure_us"]))


@dataclass(frozen=True)
class Plan:
    name: str
    steps: tuple[Step, ...]

    def to_json(self) -> dict:
        return {"name": self.name, "steps": [s.to_json() for s in self.steps]}

    @classmethod
    def from_json(cls, data: dict) -> Plan:
        return cls(data["name"], tuple(Step.from_json(s) for s in data["steps"]))


def measurement(lights: Sequence[int], *, loops: Sequence[tuple[FlashQuantity, int]] = EXPOSURE_LOOPS,
                exposure_us: int = 5000) -> Plan:
    """The BTF measurement: every exposure loop over every light (loop-major)."""
    lights = list(lights)
    if not lights:
        raise ValueError("a measurement needs at least one light")
    if len(set(lights)) != len(lights):
        raise ValueError("lights must not repeat")
    steps = []
    for loop, (fq, iso) in enumerate(loops):
        for light in lights:
            steps.append(Step(len(steps), "flash", loop, light, FlashQuantity(fq), iso, exposure_us))
    return Plan("measurement", tuple(steps))


def led_board(*, exposures_us: Sequence[int] = (250,), iso: int = 50) -> Plan:
    """Geometric calibration: the 11 x 11 LED board lit, flashes off, every camera exposes."""
    return Plan("led-board", tuple(Step(n, "led-board", n, 0, FlashQuantity.FQ0, iso, e)
                                   for n, e in enumerate(exposures_us)))


def exposure_series(*, exposures_us: Sequence[int] = tuple(250 * 2**k for k in range(8)), iso: int = 50) -> Plan:
    """Radiometric calibration: the reflectance standards under the continuous board
    light at a series of exposure times (response curves), flashes off."""
    return Plan("exposure-series", tuple(Step(n, "exposure-series", n, 0, FlashQuantity.FQ0, iso, e)
                                         for n, e in enumerate(exposures_us)))


PLANS = {"measurement": measurement, "led-board": led_board, "exposure-series": exposure_series}
