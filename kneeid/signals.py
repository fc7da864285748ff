"""Signal tools the thesis relies on (sections 4.3.3, 4.4.1): cyclic averaging, moving-average
smoothing, derivatives, charge/discharge phases and mid-stroke constant-velocity windows; and
wavelet denoising of a measured model input (:func:`wavelet_denoise`).
Plain NumPy: these prepare data, they are not differentiated through."""

import dataclasses
import functools
import math

import numpy as np


def noise_level(y: np.ndarray) -> float:
    """Robust estimate of white measurement noise: MAD of second differences / sqrt(6)."""
    d2 = np.diff(np.asarray(y, dtype=float), 2)
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0))


def moving_average(y: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average over ``window`` samples (odd; edges use a shrinking window)."""
    y = np.asarray(y, dtype=float)
    window = max(1, int(window) | 1)
    if window == 1:
        return y.copy()
    k = window // 2
    c = np.cumsum(np.concatenate([[0.0], y]))
    idx = np.arange(len(y))
    lo = np.clip(idx - k, 0, len(y))
    hi = np.clip(idx + k + 1, 0, len(y))
    return (c[hi] - c[lo]) / (hi - lo)


#: The B3-spline scaling filter of the starlet (isotropic undecimated) wavelet transform.
_B3 = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0


def _starlet(y: np.ndarray, levels: int) -> tuple[list[np.ndarray], np.ndarray]:
    """The starlet transform (the a trous algorithm with the B3 spline; Starck, Fadili and
    Murtagh 2007): details w_1..w_J and the smooth c_J, with y = c_J + sum_j w_j exactly.
    Level j smooths with holes of 2^(j-1) samples; the ends are mirrored."""
    c = np.asarray(y, dtype=float)
    n = len(c)
    details = []
    for j in range(levels):
        step = 2**j
        pad = 2 * step
        cp = np.pad(c, pad, mode="symmetric" if pad <= n else "edge")
        smooth = sum(h * cp[pad + (k - 2) * step: pad + (k - 2) * step + n] for k, h in enumerate(_B3))
        details.append(c - smooth)
        c = smooth
    return details, c


@functools.lru_cache(maxsize=None)
def _starlet_noise_gains(levels: int) -> tuple[float, ...]:
    """Standard deviation of each level's detail coefficients for unit white noise (the l2 norm
    of the level's impulse response)."""
    impulse = np.zeros(8 * 2**levels + 1)
    impulse[len(impulse) // 2] = 1.0
    details, _ = _starlet(impulse, levels)
    return tuple(float(np.sqrt(np.sum(w**2))) for w in details)


def _normal_tail_quantile(p: float) -> float:
    """k with P(Z > k) = p for a standard normal Z (bisection on erfc; 0 < p < 0.5)."""
    lo, hi = 0.0, 40.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if 0.5 * math.erfc(mid / math.sqrt(2.0)) > p else (lo, mid)
    return 0.5 * (lo + hi)


def wavelet_denoise(y: np.ndarray, sigma: float | None = None, false_alarm: float = 0.01) -> np.ndarray:
    """``y`` with its white noise removed by hard thresholding of the starlet transform.

    Each detail coefficient smaller than k sigma_j is dropped and the rest are kept whole
    (Donoho and Johnstone 1994; sigma_j the level's noise). k is the Bonferroni bound at which
    white noise leaves any of the N J coefficients (N samples, J levels) with probability
    ``false_alarm``: k = Phi^-1(1 - false_alarm / (2 N J)), 5.0 for 1 600 samples (the
    universal threshold sqrt(2 ln(N J)), 4.4 there, left a spike of 1.3 sigma on 10 of 100
    noise records). What is left of noise alone is flat but for the coarsest level's average
    over about 2^J samples (J = log2(N / 2), so the test's length); a change that stands out of
    the noise (a step, a sag, a slow ripple) is kept at the scales where it does. ``sigma``
    (y's units) defaults to :func:`noise_level`. Fewer than 8 samples are returned as they are.

    A measured model input wants this rather than a moving average where the model rectifies
    the input's noise: a chamber held against the supply through a small opening fills to
    a p_s and the path is closed above it, so it follows the noise's peaks and never its
    troughs (:func:`kneeid.batch.inputs_from_test`)."""
    y = np.asarray(y, dtype=float)
    n = len(y)
    if n < 8:
        return y.copy()
    sigma = noise_level(y) if sigma is None else float(sigma)
    levels = int(np.log2(n / 2))
    details, out = _starlet(y, levels)
    k = _normal_tail_quantile(false_alarm / (2.0 * n * levels))
    for w, gain in zip(details, _starlet_noise_gains(levels)):
        out = out + np.where(np.abs(w) > k * gain * sigma, w, 0.0)
    return out


def cyclic_average(t: np.ndarray, y: np.ndarray, period: float, skip: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
    """Average of ``y`` over the whole cycles of ``period`` s (skipping the first ``skip``),
    as the thesis does with its 11 captured cycles. Returns (t of one cycle, average, cycles)."""
    t = np.asarray(t, dtype=float)
    dt = np.median(np.diff(t))
    n = int(round(period / dt))
    cycles = (len(y) // n) - skip
    if cycles < 1:
        raise ValueError(f"record of {len(y)} samples holds no whole cycle of {n} samples")
    block = np.asarray(y)[skip * n:(skip + cycles) * n].reshape(cycles, n)
    return t[:n] - t[0], block.mean(axis=0), cycles


def first_cycles(rec, cycles: int = 1, min_seconds: float = 5.0):
    """A recording cut to the first ``cycles`` command cycles of each test that captured
    several (its ``cycles`` attribute above one and a ``signal`` with a ``frequency``),
    extended to the whole cycles covering at least ``min_seconds``.

    The reference rig captures 11 cycles of each friction and orifice test (appendix H); the
    identification's cost grows with the simulated time, and the cycles after the first add
    precision, not information another cycle lacks (the thesis averages them). Cutting keeps
    the raw samples, so the noise and its estimate are the recording's (a cyclic average of
    our own rig's cycles departs from each cycle by 2-11 noise levels: supply ripple out of
    step with the command, stick-slip positions that differ from cycle to cycle). A cut test's
    attributes add ``cycles_used``; ``cycles`` stays the number captured.

    Returns ``(recording, notes)``: a new :class:`kneeid.recording.Recording` (the input is
    not modified) and, per cut test, what was kept.
    """
    if cycles < 1:
        raise ValueError(f"cycles must be at least 1, got {cycles}")
    tests, notes = {}, {}
    for tid, test in rec.tests.items():
        a, d = test.attrs, test.data
        captured = int(a.get("cycles", 1) or 1)
        freq = (a.get("signal") or {}).get("frequency")
        keep = max(cycles, int(np.ceil(min_seconds * float(freq) - 1e-9))) if freq else captured
        if captured <= 1 or keep >= captured:
            tests[tid] = test
            continue
        t = np.asarray(d["t"], dtype=float)
        # The samples of the first ``keep`` periods from the first sample (half a sample's
        # slack, so a block-averaged record's last sample of the period is kept).
        n = int(np.searchsorted(t, t[0] + keep / float(freq) - 0.5 * float(np.median(np.diff(t)))))
        if n >= len(t):
            tests[tid] = test
            continue
        data = {k: np.asarray(v)[:n] for k, v in d.items()}
        tests[tid] = dataclasses.replace(test, attrs={**a, "cycles_used": keep}, data=data)
        notes[tid] = f"first {keep} of {captured} cycles ({n} of {len(t)} samples)"
    prov = rec.provenance
    if notes:
        prov += (f"; {len(notes)} tests cut to their first cycles by kneeid.signals.first_cycles "
                 f"(cycles {cycles}, min_seconds {min_seconds})")
    return dataclasses.replace(rec, tests=tests, provenance=prov), notes


def cycles_used(rec) -> dict:
    """The tests :func:`first_cycles` cut and how many cycles each kept (test id -> count):
    what fit.json and report.json record as ``cycles_used``; empty when nothing was cut."""
    return {t: x.attrs["cycles_used"] for t, x in rec.tests.items() if "cycles_used" in x.attrs}


def read_cycles(path, cycles: int = 1, log=print):
    """:func:`kneeid.recording.read_recording` then :func:`first_cycles` (``cycles`` 0: every
    cycle), saying what was cut: the command-line tools' way in."""
    from .recording import read_recording

    rec = read_recording(path)
    if not cycles:
        return rec
    rec, notes = first_cycles(rec, cycles)
    if notes:
        log(f"{path}: {len(notes)} multi-cycle tests cut to their first cycles (--cycles {cycles}; 0 keeps every "
            f"cycle), e.g. {next(iter(notes))}: {next(iter(notes.values()))}")
    return rec


def derivative(t: np.ndarray, y: np.ndarray, smooth: int = 1) -> np.ndarray:
    """dy/dt by central differences of the moving-averaged signal (``smooth`` samples)."""
    return np.gradient(moving_average(y, smooth), t)


def phases(u: np.ndarray, neutral: float = 5.0) -> list[tuple[int, int, str]]:
    """Segments of constant command: (start, stop, 'A_supply' | 'B_supply' | 'closed') where
    u > neutral connects A to the supply (Table I.3)."""
    u = np.asarray(u)
    edges = np.flatnonzero(np.abs(np.diff(u)) > 1e-6) + 1
    bounds = np.concatenate([[0], edges, [len(u)]])
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        level = float(np.median(u[a:b]))
        tag = "A_supply" if level > neutral + 1e-9 else "B_supply" if level < neutral - 1e-9 else "closed"
        out.append((int(a), int(b), tag))
    return out


def charge_discharge_phases(u: np.ndarray, channel: str, neutral: float = 5.0) -> list[tuple[int, int, str]]:
    """Phases of a vessel test labelled 'charge' or 'discharge' for the tested channel."""
    out = []
    for a, b, tag in phases(u, neutral):
        if tag == "closed":
            continue
        supplied = (tag == "A_supply") == (channel == "A")
        out.append((a, b, "charge" if supplied else "discharge"))
    return out


def constant_velocity_windows(t: np.ndarray, x: np.ndarray, stroke: float = 0.16, margin: float = 0.02,
                              min_speed: float = 1e-3, min_samples: int = 20) -> list[dict]:
    """Mid-stroke windows of the friction tests (section 4.3.3): stretches where the piston
    moves monotonically through the stroke's middle, more than ``margin`` from either end.
    Each window gives its sample range, the slope of a linear fit (the velocity) and the MAE
    of that fit (Eq 4.9, Fig 4.7)."""
    t, x = np.asarray(t, dtype=float), np.asarray(x, dtype=float)
    xs = moving_average(x, 11)
    v = np.gradient(xs, t)
    inside = np.abs(xs) < 0.5 * stroke - margin
    moving = np.abs(v) > min_speed
    sign = np.sign(v)
    out = []
    i, n = 0, len(t)
    while i < n:
        if inside[i] and moving[i]:
            j = i
            while j + 1 < n and inside[j + 1] and moving[j + 1] and sign[j + 1] == sign[i]:
                j += 1
            if j - i + 1 >= min_samples:
                sl = slice(i, j + 1)
                coef = np.polyfit(t[sl], x[sl], 1)
                mae = float(np.mean(np.abs(np.polyval(coef, t[sl]) - x[sl])))
                out.append({"start": i, "stop": j + 1, "velocity": float(coef[0]), "linear_fit_mae": mae})
            i = j + 1
        else:
            i += 1
    return out


def decimate(t: np.ndarray, ys: dict, factor: int) -> tuple[np.ndarray, dict]:
    """Block-average every signal over ``factor`` samples (anti-aliasing and downsampling)."""
    n = (len(t) // factor) * factor
    tt = np.asarray(t[:n]).reshape(-1, factor).mean(axis=1)
    return tt, {k: np.asarray(v[:n]).reshape(-1, factor).mean(axis=1) for k, v in ys.items()}
