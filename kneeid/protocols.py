"""Test protocols as data (thesis appendix H and sections 4.4.2, 4.6.1).

A :class:`Protocol` is one test to run on a rig: its id, kind, configuration, channel, the
command signal (the recording format's ``signal`` JSON), duration and initial state.
:func:`command` evaluates a signal description at given times.
"""

import dataclasses

import numpy as np

from .gas import P_ATM
from .thesis import thesis_scalars

P_SUPPLY = 7.0e5


@dataclasses.dataclass(frozen=True)
class Protocol:
    """One test: ``signal`` as in the recording format, ``duration`` in s, ``initial`` the
    initial [pressure of the vessel or chamber A, chamber B, x] (Pa, Pa, m)."""

    test_id: str
    kind: str
    configuration: str
    signal: dict
    duration: float
    channel: str = "A"
    initial: tuple = (P_ATM, P_ATM, 0.0)
    cycles: int = 1


def command(signal: dict, t: np.ndarray) -> np.ndarray:
    """Command (V) of a signal description at times ``t`` (s).

    square: high (offset + amplitude) for the first ``duty`` fraction of each period, then
    low (offset - amplitude); ``duty`` as a fraction (0.7) or percent (70). sine: offset +
    amplitude sin(2 pi f t). constant: ``value``.
    """
    t = np.asarray(t, dtype=float)
    kind = signal["type"]
    if kind == "square":
        duty = signal.get("duty", 0.5)
        duty = duty / 100.0 if duty > 1 else duty
        phase = np.mod(t * signal["frequency"], 1.0)
        high = phase < duty - 1e-12
        return np.where(high, signal["offset"] + signal["amplitude"], signal["offset"] - signal["amplitude"])
    if kind == "sine":
        return signal["offset"] + signal["amplitude"] * np.sin(2 * np.pi * signal["frequency"] * t + signal.get("phase", 0.0))
    if kind == "constant":
        return np.full_like(t, signal["value"])
    raise ValueError(f"unknown signal type {kind!r}")


def friction_protocols(cycles: int = 1, dataset7_hz: float | None = None) -> list[Protocol]:
    """Table H.1: 20 square waves about the neutral, 50 % duty, free rod, no load. Dataset
    7's printed 0.40 Hz (probably 0.04 Hz, errata item 4) can be overridden."""
    rows = thesis_scalars()["friction_protocol_table_H_1"]["rows"]
    out = []
    for ds, amp, off, f, duty in rows:
        if ds == 7 and dataset7_hz is not None:
            f = dataset7_hz
        sig = {"type": "square", "amplitude": amp, "offset": off, "frequency": f, "duty": duty / 100.0}
        out.append(Protocol(f"friction_{ds:02d}", "friction", "cylinder_free", sig, cycles / f,
                            initial=(P_ATM + 2e5, P_ATM + 2e5, -0.079), cycles=cycles))
    return out


def orifice_protocols(cycles: int = 1) -> list[Protocol]:
    """Table H.2: 26 levels x channel A/B x charge/discharge = 104 vessel tests (0.4 l,
    7 bar abs supply; the other channel sealed)."""
    out = []
    levels_up = [round(5.0 + 0.2 * i, 2) for i in range(26)]      # 5.0 .. 10.0
    levels_dn = [round(5.0 - 0.2 * i, 2) for i in range(26)]      # 5.0 .. 0.0
    for lv in levels_up:
        small = lv <= 5.6 + 1e-9
        f, duty = (0.05, 0.9) if small else (0.2, 0.7)
        sig = {"type": "square", "amplitude": lv / 2, "offset": lv / 2, "frequency": f, "duty": duty}
        tag = f"{lv:.1f}".replace(".", "p")
        out.append(Protocol(f"orifice_A_charge_{tag}", "orifice_charge", "vessel", sig, cycles / f, "A",
                            (P_ATM, P_ATM, 0.0), cycles))
        out.append(Protocol(f"orifice_B_discharge_{tag}", "orifice_discharge", "vessel", sig, cycles / f, "B",
                            (P_SUPPLY, P_ATM, 0.0), cycles))
    for lv in levels_dn:
        small = lv >= 4.4 - 1e-9
        f, duty = (0.05, 0.1) if small else (0.2, 0.3)
        sig = {"type": "square", "amplitude": (10 - lv) / 2, "offset": (10 + lv) / 2, "frequency": f, "duty": duty}
        tag = f"{lv:.1f}".replace(".", "p")
        out.append(Protocol(f"orifice_A_discharge_{tag}", "orifice_discharge", "vessel", sig, cycles / f, "A",
                            (P_ATM, P_ATM, 0.0), cycles))
        out.append(Protocol(f"orifice_B_charge_{tag}", "orifice_charge", "vessel", sig, cycles / f, "B",
                            (P_SUPPLY, P_ATM, 0.0), cycles))
    return out


#: Amplitude (V) of the free-rod 2 Hz sine about 5.1 V that meets Table 3.4 (5.17 mm range of
#: motion, 53 mm/s) on the thesis model while staying mid-stroke; found by
#: ``experiments/size_free_rod_sine.py`` (bisection on the nominal circuit).
FREE_ROD_SINE_AMPLITUDE = 0.62


def dynamic_protocols(duration: float = 5.5) -> list[Protocol]:
    """Dynamic tests: 2 Hz sine on the vessel (2.5 V about 5 V, section 4.4.2, channel A);
    fixed-rod 2 Hz sine (section 4.6.1); free-rod square wave (quasi-static, Fig 4.26);
    free-rod 2 Hz sine meeting Table 3.4 mid-stroke (Fig 4.27)."""
    p_mid = (P_ATM + 3e5, P_ATM + 3e5 * 1.96 / 1.65, 0.0)
    return [
        Protocol("vessel_sine_2Hz", "orifice_dynamic", "vessel",
                 {"type": "sine", "amplitude": 2.5, "offset": 5.0, "frequency": 2.0}, duration, "A",
                 (4.0e5, P_ATM, 0.0), int(round(2.0 * duration))),
        Protocol("fixed_rod_sine_2Hz", "fixed_rod", "cylinder_fixed",
                 {"type": "sine", "amplitude": 1.0, "offset": 5.1, "frequency": 2.0}, duration, "A",
                 p_mid, int(round(2.0 * duration))),
        Protocol("free_rod_square", "free_rod", "cylinder_free",
                 {"type": "square", "amplitude": 0.8, "offset": 5.12, "frequency": 0.16, "duty": 0.5},
                 1 / 0.16, "A", (P_ATM + 2e5, P_ATM + 2e5, -0.079), 1),
        Protocol("free_rod_sine_2Hz", "free_rod", "cylinder_free",
                 {"type": "sine", "amplitude": FREE_ROD_SINE_AMPLITUDE, "offset": 5.1, "frequency": 2.0},
                 duration, "A", p_mid, int(round(2.0 * duration))),
    ]


def diagnosis_protocols() -> list[Protocol]:
    """A compact set for diagnosis scenarios (about 2 minutes of tests): seven orifice tests
    spread over both channels, both directions, small and large openings; the vessel, fixed-rod
    and free-rod 2 Hz sines; a fixed-rod square wave; four friction square waves of Table H.1
    and the quasi-static free-rod square wave."""
    orifice = {p.test_id: p for p in orifice_protocols()}
    keep = ["orifice_A_charge_5p4", "orifice_A_charge_7p0", "orifice_A_charge_9p0", "orifice_A_discharge_2p0",
            "orifice_B_charge_1p0", "orifice_B_discharge_5p4", "orifice_B_discharge_8p0"]
    friction = {p.test_id: p for p in friction_protocols()}
    dyn = dynamic_protocols()
    p_mid = (P_ATM + 3e5, P_ATM + 3e5 * 1.96 / 1.65, 0.0)
    fixed_square = Protocol("fixed_rod_square", "fixed_rod", "cylinder_fixed",
                            {"type": "square", "amplitude": 1.0, "offset": 5.1, "frequency": 0.4, "duty": 0.5},
                            5.0, "A", p_mid, 2)
    return ([orifice[k] for k in keep] + [friction[k] for k in ("friction_15", "friction_17", "friction_19")]
            + dyn + [fixed_square])


def all_protocols(cycles: int = 1) -> list[Protocol]:
    return friction_protocols(cycles) + orifice_protocols(cycles) + dynamic_protocols()


def protocol_groups() -> dict:
    """Names usable with ``kneeid generate --protocols``."""
    return {"friction": friction_protocols, "orifice": orifice_protocols, "dynamic": dynamic_protocols,
            "diagnosis": diagnosis_protocols}
