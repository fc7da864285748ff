"""Benchmark of orifice flow models on a recording's vessel tests (thesis section 4.4.2).

For each model (a flow function with a discharge coefficient), the valve tables are
identified on the orifice training tests with Table 4.2's free parameters (the columns the
flow function declares in ``table_parameters``; the rest held) and bounds, starting from the
model's own appendix I tables; then every vessel test is simulated and the vessel-pressure MAE
(Eq 4.9) is tabulated per command level, channel and charge/discharge, and summarised for small
openings, medium-large openings and the 2 Hz sine test. The verdict sentences are computed
from those numbers.

A new flow function joins the comparison by being one new :class:`AbstractFlowFunction`
subclass: pass ``{"name": circuit_with_it}`` as ``models``.
"""

import csv
import dataclasses
import io
import json
import time
from pathlib import Path

import equinox as eqx
import numpy as np

from .circuit import Circuit, thesis_circuit
from .fit import _sigmas, _signal_level, _write_json, default_split, fit, metrics, simulate_tests
from .recording import Recording

#: The thesis's two reference MAEs for the 2 Hz sine test with the extended model (section 4.4.2).
THESIS_SINE_MAE_PA = {"constant": 3.88e3, "pugi": 11.61e3}
#: Flow functions and discharge coefficients compared by default.
DEFAULT_FLOWS = ("theoretical", "iso1989", "extended", "iso2013")
DEFAULT_DISCHARGES = ("constant", "pugi")
#: Models whose MAEs all lie below this fraction of the vessel tests' pressure span are said
#: to agree (section 4.4.2 compares MAEs of a few kPa on a ~6 bar span).
AGREE_FRACTION = 0.005


def default_models(flows=DEFAULT_FLOWS, discharges=DEFAULT_DISCHARGES) -> dict[str, Circuit]:
    """name -> starting circuit (the thesis tables of that variant), e.g. "extended/constant"."""
    return {f"{f}/{d}": thesis_circuit(f, d) for f in flows for d in discharges}


#: The thesis's identified orifice models (Tables I.4-I.15: each flow function with each
#: discharge coefficient, its own tables), among which :func:`select_flow_model` chooses.
THESIS_MODELS = tuple(f"{f}/{d}" for f in ("extended", "iso1989", "theoretical") for d in DEFAULT_DISCHARGES)
#: :func:`select_flow_model` leaves the default model only for one whose vessel tests' mean
#: squared normalised residual is this many times smaller. Measured (session 48, 5 fitted
#: vessel tests of the diagnosis protocols, each rig's true model at 1.3-1.5, the noise): on
#: kneeid's own rig with a concealed valve effect (null offset 4 mV, leakage 5.7e-12 and
#: 9e-12 kg/(s Pa)) extended/constant 10.6-35.2 and every other model 561-1.9e5; on rigs
#: built on another thesis model the default 599 (extended with Pugi's Cd) to 1.9e5, the next-best
#: other model 2 460 or more.
SELECT_FACTOR = 10.0


def select_flow_model(rec: Recording, test_ids, models=THESIS_MODELS, default: str = "extended/constant",
                      factor: float = SELECT_FACTOR, log=print, cache: Path | None = None) -> tuple[str, Circuit, dict]:
    """Which of the thesis's orifice models the recording's vessel tests ``test_ids`` follow:
    each model (``"flow/discharge"``, its appendix I tables, nothing fitted) simulates the
    tests, and its score is the mean over tests of the mean squared vessel-pressure residual
    over the noise level (1 at the noise; the sensor offset adds alike to every model).
    ``default`` is kept unless another model scores ``factor`` times lower: the tables are
    re-identified afterwards, so the choice is of the model's form, and it is only left on
    evidence no concealed effect of the default's form produces (:data:`SELECT_FACTOR`).
    Returns (name, circuit, name -> score); with no vessel test, the default with no scores.
    ``cache``: a JSON file of the scores, reused by a rerun on the same tests (their ids and
    pressure data's sums and lengths), models and default, and rewritten otherwise."""
    ves = [t for t in test_ids if rec.tests[t].configuration == "vessel" and "p_vessel" in rec.tests[t].data]
    make = lambda n: thesis_circuit(*n.split("/"))
    if not ves:
        return default, make(default), {}
    key = {"tests": {t: [float(np.sum(rec.tests[t].data["p_vessel"])), len(rec.tests[t].data["p_vessel"])] for t in ves},
           "models": list(dict.fromkeys((default,) + tuple(models))), "default": default}
    if cache is not None and Path(cache).exists():
        try:
            doc = json.loads(Path(cache).read_text())
        except (OSError, ValueError):
            doc = {}
        if doc.get("key") == key:
            scores = {k: (np.inf if v is None else float(v)) for k, v in doc["scores"].items()}
            chosen = _choose(scores, default, factor)
            log(f"  orifice model: {chosen} (scores reused from {cache})")
            return chosen, make(chosen), scores
    sigma = _sigmas(rec, ves)["p_vessel"]
    scores = {}
    for name in key["models"]:
        try:
            sims = simulate_tests(make(name), rec, ves)
            s = float(np.mean([np.mean(((sims[t]["p_vessel"] - rec.tests[t].data["p_vessel"]) / sigma) ** 2)
                               for t in ves]))
        except Exception:  # noqa: BLE001 - a model whose solve fails does not follow the tests
            s = np.inf
        scores[name] = s if np.isfinite(s) else np.inf
    chosen = _choose(scores, default, factor)
    if cache is not None:
        _write_json(Path(cache), {"key": key, "scores": scores_json(scores), "chosen": chosen})
    log(f"  orifice model: {chosen} (vessel tests' mean squared residual over the noise: "
        + ", ".join(f"{n} {v:.3g}" for n, v in sorted(scores.items(), key=lambda kv: kv[1])) + ")")
    return chosen, make(chosen), scores


def _choose(scores: dict, default: str, factor: float) -> str:
    best = min(scores, key=scores.get)
    return best if scores[best] * factor < scores[default] else default


def scores_json(scores: dict) -> dict:
    """:func:`select_flow_model`'s scores for JSON: a model whose solve failed (inf) as null."""
    return {k: (float(v) if np.isfinite(v) else None) for k, v in scores.items()}


def groups_for(circuit: Circuit) -> tuple[str, ...]:
    """Parameter groups identified for a model: its flow function's table columns (Table 4.2),
    plus a trainable scalar of the flow function where it has one (the 2013 cracking pressure)."""
    flow = circuit.valve.flow
    groups = tuple(f"valve.{p}" for p in flow.table_parameters)
    if hasattr(flow, "cracking_pressure"):
        groups += ("valve.cracking_pressure",)
    return groups


def _describe(test, u_neutral: float, small_band: float) -> dict:
    a = test.attrs
    sig = a.get("signal", {})
    if sig.get("type") == "sine":
        return {"channel": a.get("channel"), "kind": "sine", "level_V": None, "opening": "sine"}
    level = _signal_level(test)
    kind = "charge" if test.kind == "orifice_charge" else "discharge"
    opening = "small" if abs(level - u_neutral) <= small_band + 1e-9 else "medium-large"
    return {"channel": a.get("channel"), "kind": kind, "level_V": level, "opening": opening}


def _training_loss(circuit: Circuit, rec: Recording, train) -> float:
    sims = simulate_tests(circuit, rec, train)
    return float(sum(np.sum((sims[t]["p_vessel"] - rec.tests[t].data["p_vessel"]) ** 2) for t in train))


def _best_start(name, start: Circuit, fitted: dict, rec: Recording, train) -> tuple[Circuit, str]:
    """The model's own tables, or the identified tables of an already fitted model that it
    nests (its table columns a subset of this model's, same discharge coefficient), whichever
    simulates the training tests better."""
    cols = set(start.valve.flow.table_parameters)
    cands = [(start, "own tables")]
    for other, c in fitted.items():
        if set(c.valve.flow.table_parameters) <= cols and c.valve.cd.name == start.valve.cd.name:
            v = c.valve
            cands.append((eqx.tree_at(lambda cc: (cc.valve.A_inlet, cc.valve.A_exhaust, cc.valve.B_inlet,
                                                  cc.valve.B_exhaust, cc.valve.cd),
                                      start, (v.A_inlet, v.A_exhaust, v.B_inlet, v.B_exhaust, v.cd)),
                          f"identified tables of {other}"))
    if len(cands) == 1:
        return cands[0]
    losses = [_training_loss(c, rec, train) for c, _ in cands]
    return cands[int(np.argmin(losses))]


@dataclasses.dataclass
class FlowComparison:
    """Rows (one per model and test), per-model fit information, the summary table and the
    verdict sentences. ``small_band_V``: an opening is small when its command is within this
    many volts of the neutral command."""

    rows: list
    fits: dict
    summary: dict
    verdict: list
    small_band_V: float
    sims: dict = dataclasses.field(default_factory=dict, repr=False)

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=["model", "test", "channel", "kind", "level_V", "opening", "heldout",
                                            "mae_Pa", "rmse_Pa"])
        w.writeheader()
        for r in self.rows:
            w.writerow(r)
        return buf.getvalue()

    def markdown(self) -> str:
        models = list(self.summary)
        out = ["# Flow-function comparison", "",
               f"Vessel pressure MAE (kPa). Small openings: command within {self.small_band_V:g} V of neutral.", "",
               "| model | small openings (median) | medium-large (median) | held-out (median) | 2 Hz sine | fit (s) |",
               "|---|---|---|---|---|---|"]
        for m in models:
            s = self.summary[m]
            f = lambda v: "n/a" if v is None else f"{v / 1e3:.3f}"
            out.append(f"| {m} | {f(s['small'])} | {f(s['medium-large'])} | {f(s['heldout'])} | {f(s['sine'])} | "
                       f"{self.fits[m]['seconds']:.0f} |")
        out += ["", "## Verdict", ""] + [f"- {v}" for v in self.verdict]
        out += ["", "## Every test", "", "| model | test | channel | kind | level (V) | MAE (kPa) |", "|---|---|---|---|---|---|"]
        for r in self.rows:
            lv = "" if r["level_V"] is None else f"{r['level_V']:.1f}"
            out.append(f"| {r['model']} | {r['test']} | {r['channel']} | {r['kind']} | {lv} | {r['mae_Pa'] / 1e3:.3f} |")
        return "\n".join(out) + "\n"


def _median(v):
    v = [x for x in v if x is not None and np.isfinite(x)]
    return float(np.median(v)) if v else None


def _verdict(summary: dict) -> list[str]:
    """Plain sentences, each computed from the summary numbers."""
    out = []
    have = {m: s for m, s in summary.items() if s["small"] is not None}
    if len(have) >= 2:
        order = sorted(have, key=lambda m: have[m]["small"])
        best, second = order[0], order[1]
        ratio = have[second]["small"] / max(have[best]["small"], 1e-12)
        margin = ("by a wide margin" if ratio >= 2.0 else "clearly" if ratio >= 1.25 else "narrowly" if ratio >= 1.05
                  else "with no real margin")
        out.append(f"Small openings: {best} fits best {margin} (median MAE {have[best]['small'] / 1e3:.2f} kPa; "
                   f"next {second}, {have[second]['small'] / 1e3:.2f} kPa, {ratio:.2f}x).")
    ml = {m: s["medium-large"] for m, s in summary.items() if s["medium-large"] is not None}
    span = next((s["pressure_span"] for s in summary.values() if s.get("pressure_span")), None)
    by_cd = {}
    for m, v in ml.items():
        by_cd.setdefault(m.split("/")[-1] if "/" in m else "", {})[m] = v
    for cd, vals in sorted(by_cd.items()):
        if len(vals) < 2:
            continue
        lo, hi = min(vals.values()), max(vals.values())
        spread = hi / max(lo, 1e-12)
        best = min(vals, key=vals.get)
        label = f" with {cd} Cd" if cd else ""
        # Practical agreement: within 25 % of each other, or all within AGREE_FRACTION of the
        # tests' pressure span (where every model is close to the data, ratios of small
        # numbers mean little).
        close = span is not None and hi <= AGREE_FRACTION * span
        if spread <= 1.25 or close:
            why = (f"within {100 * (spread - 1):.0f} % of each other" if spread <= 1.25 else
                   f"all below {100 * AGREE_FRACTION:g} % of the {span / 1e3:.0f} kPa pressure span")
            out.append(f"Medium-large openings{label}: the {len(vals)} flow functions agree (median MAE "
                       f"{lo / 1e3:.2f}-{hi / 1e3:.2f} kPa, {why}).")
        else:
            out.append(f"Medium-large openings{label}: the flow functions differ (median MAE {lo / 1e3:.2f}-"
                       f"{hi / 1e3:.2f} kPa, {spread:.2f}x); {best} is best.")
    for m, s in summary.items():
        if s["sine"] is None:
            continue
        cd = m.split("/")[-1]
        ref = THESIS_SINE_MAE_PA.get(cd)
        tail = f" (thesis, extended with {cd} Cd: {ref / 1e3:.2f} kPa)" if ref is not None else ""
        out.append(f"2 Hz sine: {m} MAE {s['sine'] / 1e3:.2f} kPa{tail}.")
    pairs = {}
    for m, s in summary.items():
        if "/" in m and s["small"] is not None and s["medium-large"] is not None:
            f, cd = m.rsplit("/", 1)
            pairs.setdefault(f, {})[cd] = _median([s["small"], s["medium-large"]])
    both = {f: p for f, p in pairs.items() if "constant" in p and "pugi" in p}
    if both:
        wins = [f for f, p in both.items() if p["constant"] < p["pugi"]]
        out.append(f"Discharge coefficient: constant Cd gives the lower MAE for {len(wins)} of {len(both)} flow "
                   f"functions{' (' + ', '.join(sorted(wins)) + ')' if wins else ''}.")
    return out


def compare_flow(rec: Recording, models: dict[str, Circuit] | None = None, train: list | None = None,
                 tests: list | None = None, max_steps: int = 8, small_band_V: float = 1.0, log=print,
                 checkpoint_dir: Path | None = None) -> FlowComparison:
    """Identify each model's valve tables on the orifice training tests of ``rec`` and compare
    the vessel-pressure MAE of every vessel test (``tests``, default all). ``train`` defaults
    to :func:`kneeid.fit.default_split`'s training vessel tests."""
    models = default_models() if models is None else models
    vessel = [t for t in rec.tests if rec.tests[t].configuration == "vessel"]
    if not vessel:
        raise ValueError(f"{rec.path}: no vessel tests to compare flow functions on")
    tests = vessel if tests is None else [t for t in tests if t in vessel]
    if train is None:
        tr, held = default_split(rec)
        train = [t for t in tr if t in vessel and rec.tests[t].kind in ("orifice_charge", "orifice_discharge")]
    held = set(tests) - set(train)
    rows, fits, sims_all, fitted = [], {}, {}, {}
    # Models with fewer table columns first, so that a model that nests them can start from
    # their identified tables (it then does no worse than they do on the training tests).
    order = sorted(models, key=lambda n: len(models[n].valve.flow.table_parameters))
    for k, name in enumerate(order):
        t0 = time.time()
        start, start_from = _best_start(name, models[name], fitted, rec, train)
        groups = groups_for(start)
        log(f"[{k + 1}/{len(models)}] {name}: identifying {', '.join(groups)} on {len(train)} tests "
            f"(start: {start_from})")
        ck = None if checkpoint_dir is None else Path(checkpoint_dir) / f"checkpoint_{name.replace('/', '_')}.npz"
        res = fit(start, rec, train, groups, window=None, max_steps=max_steps, log=lambda s: log("    " + s),
                  checkpoint=ck)
        sims = simulate_tests(res.circuit, rec, tests)
        m = metrics(rec, sims)
        un = float(res.circuit.valve.u_neutral)
        for tid in tests:
            d = _describe(rec.tests[tid], un, small_band_V)
            rows.append({"model": name, "test": tid, **d, "heldout": tid in held,
                         "mae_Pa": m[tid]["p_vessel"]["mae"], "rmse_Pa": m[tid]["p_vessel"]["rmse"]})
        fitted[name] = res.circuit
        fits[name] = {"groups": list(groups), "start": start_from, "iterations": res.iterations,
                      "converged": res.converged,
                      "loss": res.loss_history[-1] if res.loss_history else None, "seconds": time.time() - t0,
                      "failures": res.failures, "flow_function": start.valve.flow.name,
                      "discharge_coefficient": start.valve.cd.name}
        sims_all[name] = sims
        log(f"    {name}: median MAE {np.median([r['mae_Pa'] for r in rows if r['model'] == name]) / 1e3:.3f} kPa "
            f"({time.time() - t0:.0f} s)")
    rows.sort(key=lambda r: list(models).index(r["model"]))
    span = _median([float(np.ptp(rec.tests[t].data["p_vessel"])) for t in tests])
    summary = {}
    for name in models:
        mine = [r for r in rows if r["model"] == name]
        summary[name] = {
            "small": _median([r["mae_Pa"] for r in mine if r["opening"] == "small"]),
            "medium-large": _median([r["mae_Pa"] for r in mine if r["opening"] == "medium-large"]),
            "heldout": _median([r["mae_Pa"] for r in mine if r["heldout"] and r["opening"] != "sine"]),
            "sine": _median([r["mae_Pa"] for r in mine if r["opening"] == "sine"]),
            "pressure_span": span,
        }
    return FlowComparison(rows, fits, summary, _verdict(summary), small_band_V, sims_all)


def plot_comparison(cmp: FlowComparison, rec: Recording, out: Path) -> list[Path]:
    """Figures like the thesis's 4.18/4.19/4.21 (MAE against command, per channel) and
    4.20/4.22 (measured against simulated vessel pressure: a small opening, a mid opening, the
    2 Hz sine). Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plots import save

    out = Path(out)
    files = []
    models = list(cmp.summary)
    for ch in sorted({r["channel"] for r in cmp.rows if r["level_V"] is not None}):
        fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
        for ax, kind in zip(axes, ("charge", "discharge")):
            for m in models:
                pts = sorted((r["level_V"], r["mae_Pa"]) for r in cmp.rows
                             if r["model"] == m and r["channel"] == ch and r["kind"] == kind)
                if pts:
                    ax.plot(*zip(*[(u, e / 1e3) for u, e in pts]), marker="o", ms=3, label=m)
            ax.set_title(f"channel {ch}, {kind}")
            ax.set_xlabel("command level (V)")
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("vessel pressure MAE (kPa)")
        for ax in axes:
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
        save(fig, out / f"mae_vs_command_{ch}.png")
        files.append(out / f"mae_vs_command_{ch}.png")
    picks = {}
    desc = {r["test"]: r for r in cmp.rows if r["model"] == models[0]}
    levels = [(abs(r["level_V"] - 5.0), t) for t, r in desc.items() if r["level_V"] is not None and r["kind"] == "charge"]
    small = [x for x in levels if x[0] > 0.1 and desc[x[1]]["opening"] == "small"]
    if small:
        picks["small_opening"] = min(small)[1]
    mid = [x for x in levels if desc[x[1]]["opening"] == "medium-large"]
    if mid:
        picks["mid_opening"] = min(mid, key=lambda x: abs(x[0] - 1.6))[1]
    sine = [t for t, r in desc.items() if r["opening"] == "sine"]
    if sine:
        picks["sine_2Hz"] = sine[0]
    for label, tid in picks.items():
        test = rec.tests[tid]
        t = test.data["t"]
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.plot(t, test.data["p_vessel"] / 1e5, "k", lw=1.5, label="measured")
        for m in models:
            ax.plot(t, cmp.sims[m][tid]["p_vessel"] / 1e5, lw=1, label=m)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("vessel pressure (bar abs)")
        ax.set_title(f"{label.replace('_', ' ')}: {tid}")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        save(fig, out / f"verification_{label}.png")
        files.append(out / f"verification_{label}.png")
    return files


def run_compare_cli(args):
    """``kneeid compare-flow FILE --out DIR``."""
    from .flow import DISCHARGE_COEFFICIENTS, FLOW_FUNCTIONS
    from .signals import read_cycles

    rec = read_cycles(args.file, getattr(args, "cycles", 1))
    for f in args.flow_functions:
        if f not in FLOW_FUNCTIONS:
            raise SystemExit(f"kneeid compare-flow: unknown flow function {f!r}; choose from {sorted(FLOW_FUNCTIONS)}")
    for d in args.discharge:
        if d not in DISCHARGE_COEFFICIENTS:
            raise SystemExit(f"kneeid compare-flow: unknown discharge coefficient {d!r}; "
                             f"choose from {sorted(DISCHARGE_COEFFICIENTS)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, flush=True)
    cmp = compare_flow(rec, default_models(args.flow_functions, args.discharge), max_steps=args.max_steps,
                       small_band_V=args.small_band, log=log, checkpoint_dir=out)
    for name, text in (("comparison.csv", cmp.csv()), ("comparison.md", cmp.markdown())):
        tmp = out / (name + ".tmp")
        tmp.write_text(text)
        tmp.replace(out / name)
    _write_json(out / "comparison.json", {"recording": rec.path, "small_band_V": cmp.small_band_V,
                                          "summary": cmp.summary, "verdict": cmp.verdict, "fits": cmp.fits,
                                          "thesis_sine_mae_Pa": THESIS_SINE_MAE_PA, "rows": cmp.rows})
    if not args.no_plots:
        plot_comparison(cmp, rec, out)
    for v in cmp.verdict:
        log(v)
    log(f"wrote {out / 'comparison.md'}, comparison.csv, comparison.json")
