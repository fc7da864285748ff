"""Command-line interface: ``kneeid generate | import | info | simulate | fit | compare-flow``.

User errors (bad files, bad options) print one clear line and exit with status 2, without a
traceback. float64 is switched on here, at the entry point.
"""

import argparse
import json
import sys
import time
from pathlib import Path


def _progress(i, n, name, t0=[None]):
    if t0[0] is None:
        t0[0] = time.time()
    print(f"[{i:4d}/{n}] {name}  ({time.time() - t0[0]:.1f} s)", file=sys.stderr, flush=True)


def cmd_generate(args):
    from .protocols import all_protocols, protocol_groups
    from .recording import write_recording
    from .rig import EFFECTS, VirtualRig

    effects = {}
    for item in args.effects or []:
        name, _, spec = item.partition("=")
        if name not in EFFECTS:
            raise SystemExit(f"kneeid generate: unknown effect {name!r}; choose from {', '.join(sorted(EFFECTS))}")
        effects[name] = json.loads(spec) if spec else {}
    groups = protocol_groups()
    if args.protocols:
        protos = []
        for g in args.protocols:
            if g in groups:
                protos += groups[g]() if g in ("dynamic", "diagnosis") else groups[g](args.cycles)
            else:
                matches = [p for p in all_protocols(args.cycles) if p.test_id == g]
                if not matches:
                    raise SystemExit(f"kneeid generate: unknown protocol {g!r}; use friction, orifice, dynamic or a test id")
                protos += matches
    else:
        protos = all_protocols(args.cycles)
    rig = VirtualRig(effects=effects, seed=args.seed, noise_scale=args.noise_scale)
    if Path(args.out).exists() and not args.force:
        raise SystemExit(f"kneeid generate: {args.out} exists; refusing to overwrite it (use --force)")
    rec = rig.record(protos, output_rate_hz=args.sample_rate, progress=_progress)
    write_recording(rec, args.out, overwrite=args.force)
    print(f"wrote {len(rec.tests)} tests to {args.out} (synthetic; effects: {sorted(effects) or 'none'})")


def cmd_import(args):
    from .importers import import_csv, import_labview, import_zillen
    from .recording import write_recording

    if args.format == "zillen":
        rec = import_zillen(args.inputs)
    elif args.format == "labview":
        rec = import_labview(args.inputs, args.calibration, args.attrs)
    else:
        rec = import_csv(args.inputs, args.attrs)
    write_recording(rec, args.out, overwrite=args.force)
    print(f"wrote {len(rec.tests)} tests to {args.out}")


def cmd_info(args):
    from .recording import read_recording

    rec = read_recording(args.file)
    print(f"{args.file}: {len(rec.tests)} tests; rig: {rec.rig}")
    print(f"provenance: {rec.provenance[:300]}{'...' if len(rec.provenance) > 300 else ''}")
    for tid, t in rec.tests.items():
        print(f"  {tid:32s} {t.kind:18s} {t.configuration:16s} {len(t):7d} samples  "
              f"{t.data['t'][-1] - t.data['t'][0]:7.2f} s  {sorted(t.data)}")


def cmd_simulate(args):
    import numpy as np

    from .batch import inputs_from_test, measured
    from .circuit import simulate_float32, thesis_circuit
    from .plots import plot_test
    from .recording import read_recording

    rec = read_recording(args.file)
    circuit = thesis_circuit(args.flow_function, args.discharge)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = {}
    ids = args.tests or list(rec.tests)
    for i, tid in enumerate(ids):
        test = rec.tests[tid]
        t0 = time.time()
        if args.float32:
            sim = simulate_float32(circuit, test.configuration, inputs_from_test(test))
        else:
            sim = circuit.simulate(test.configuration, inputs_from_test(test))
        wall = time.time() - t0
        rows[tid] = {k: float(np.mean(np.abs(np.asarray(sim.signals[k]) - y))) for k, y in measured(test).items()}
        rows[tid]["seconds"] = wall
        rows[tid]["steps"] = int(sim.num_steps)
        rows[tid]["precision"] = "float32" if args.float32 else "float64"
        if args.plots:
            plot_test(out / f"{tid}.png", test, {k: np.asarray(v) for k, v in sim.signals.items()})
        _progress(i + 1, len(ids), f"{tid}: " + ", ".join(f"{k} MAE {v:.4g}" for k, v in rows[tid].items() if k not in ("seconds", "steps", "precision")))
    (out / "simulate.json").write_text(json.dumps(rows, indent=1))
    print(f"wrote {out / 'simulate.json'}")


def cmd_fit(args):
    from .fit import run_fit_cli

    run_fit_cli(args)


def cmd_diagnose(args):
    from .diagnose import run_diagnose_cli

    run_diagnose_cli(args)


def cmd_compare_flow(args):
    from .compare import run_compare_cli

    run_compare_cli(args)


def _cycles(v: str) -> int:
    n = int(v)
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be 0 (every cycle) or more, got {n}")
    return n


def _cycles_option(p):
    p.add_argument("--cycles", type=_cycles, default=1,
                   help="of a test that captured several command cycles, use the first N (extended to whole "
                        "cycles covering 5 s; kneeid.signals.first_cycles); 0: every cycle (default 1)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kneeid", description=__doc__.splitlines()[0])
    p.add_argument("--cpu-devices", type=int, default=None,
                   help="host CPU devices that batches are split across (default: one per core; "
                        "ignored where XLA_FLAGS sets a host device count)")
    sub = p.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="write a synthetic recording from the virtual rig")
    g.add_argument("--out", required=True)
    g.add_argument("--effects", nargs="*", help="hidden effects, NAME or NAME='{\"param\": value}'")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--protocols", nargs="*", help="friction, orifice, dynamic, diagnosis, or test ids (default: all)")
    g.add_argument("--cycles", type=int, default=1, help="command cycles per friction/orifice test")
    g.add_argument("--sample-rate", type=float, default=None, help="decimate the 1 kHz capture to this rate")
    g.add_argument("--noise-scale", type=float, default=1.0)
    g.add_argument("--force", action="store_true", help="replace --out if it exists")
    g.set_defaults(func=cmd_generate)

    i = sub.add_parser("import", help="convert logs (LabVIEW text, CSV, Zillen seal friction) to a recording")
    i.add_argument("format", choices=["labview", "csv", "zillen"])
    i.add_argument("inputs", nargs="+")
    i.add_argument("--out", required=True)
    i.add_argument("--calibration", help="TOML sensor calibration (labview)")
    i.add_argument("--attrs", help="JSON file of test attributes (labview, csv)")
    i.add_argument("--force", action="store_true")
    i.set_defaults(func=cmd_import)

    n = sub.add_parser("info", help="validate a recording and list its tests")
    n.add_argument("file")
    n.set_defaults(func=cmd_info)

    s = sub.add_parser("simulate", help="simulate a recording's tests with the thesis model")
    s.add_argument("file")
    s.add_argument("--out", required=True)
    s.add_argument("--tests", nargs="*")
    s.add_argument("--flow-function", default="extended")
    s.add_argument("--discharge", default="constant")
    s.add_argument("--plots", action="store_true")
    s.add_argument("--float32", action="store_true",
                   help="simulate in float32 at rtol = atol = 1e-5 (kneeid.simulate_float32): faster, within 1 um and "
                        "a few Pa of float64 on the free rod; identification always uses float64")
    s.set_defaults(func=cmd_simulate)

    f = sub.add_parser("fit", help="identify the circuit's parameters on a recording")
    f.add_argument("file")
    f.add_argument("--out", required=True)
    f.add_argument("--tests", nargs="*", help="test ids to fit (default: all)")
    f.add_argument("--holdout", nargs="*", default=None, help="test ids held out for validation")
    f.add_argument("--train", nargs="*", default=None, choices=["orifice", "cylinder", "joint"],
                   help="stages to run, in order (default: orifice cylinder joint)")
    f.add_argument("--flow-function", default="auto", choices=["auto", "theoretical", "iso1989", "extended", "iso2013"],
                   help="orifice flow function; auto (default): the thesis model (Tables I.4-I.15) the training vessel "
                        "tests follow, the extended one unless another fits them 10x better (kneeid.compare.select_flow_model)")
    f.add_argument("--discharge", default="auto", choices=["auto", "constant", "pugi"],
                   help="discharge coefficient; auto (default): chosen with the flow function")
    f.add_argument("--start", default="thesis", help="thesis | perturbed:SEED")
    f.add_argument("--table-prior", default="start", choices=["start", "table"],
                   help="valve tables' smoothness prior on the correction to the start tables ('start', default) or, "
                        "between visited entries, on the tables themselves ('table')")
    f.add_argument("--init-tables", default="best", choices=["best", "start"],
                   help="orifice stage's start tables: per path the start's or the classic per-test procedure's, "
                        "whichever simulates that path's orifice tests better ('best', default), or the start's")
    f.add_argument("--max-steps", type=int, default=6, help="LM iterations per stage (the joint stage gets a third); a stage still far from the noise (2 L / n > 1.5) goes on, up to 5x")
    f.add_argument("--window", type=float, default=1.0, help="multiple-shooting window length (s)")
    f.add_argument("--joint-window", type=float, default=None,
                   help="the joint stage's window length (s; default: --window)")
    f.add_argument("--no-plots", action="store_true")
    f.add_argument("--no-friction-map", action="store_true",
                   help="do not start the friction from the quasi-static friction map (section 4.3.3)")
    f.add_argument("--no-sensor-offsets", action="store_true",
                   help="do not fit a constant offset per sensor (kneeid.effects.SensorOffsets)")
    _cycles_option(f)
    f.set_defaults(func=cmd_fit)
    c = sub.add_parser("compare-flow", help="identify and compare orifice flow models on the vessel tests")
    c.add_argument("file")
    c.add_argument("--out", required=True)
    c.add_argument("--flow-functions", nargs="+", default=["theoretical", "iso1989", "extended", "iso2013"])
    c.add_argument("--discharge", nargs="+", default=["constant", "pugi"])
    c.add_argument("--max-steps", type=int, default=8, help="LM iterations per model")
    c.add_argument("--small-band", type=float, default=1.0, help="small opening: command within this many V of neutral")
    c.add_argument("--no-plots", action="store_true")
    _cycles_option(c)
    c.set_defaults(func=cmd_compare_flow)
    d = sub.add_parser("diagnose", help="locate the nominal model's mismatch, name the missing physics, model it")
    d.add_argument("file")
    d.add_argument("--out", required=True)
    d.add_argument("--candidates", nargs="*", default=None, help="effects to consider (default: all that apply)")
    d.add_argument("--top", type=int, default=3, help="candidates fitted after the ranking")
    d.add_argument("--rivals", type=int, default=1,
                   help="further candidates fitted among those acting in a regime of the best-ranked one")
    d.add_argument("--alpha", type=float, default=1e-3, help="level of the acceptance tests")
    d.add_argument("--max-steps", type=int, default=20, help="LM iterations of the nominal fit")
    d.add_argument("--candidate-steps", type=int, default=8, help="LM iterations of each candidate fit")
    d.add_argument("--profile-steps", type=int, default=8,
                   help="most LM iterations re-fitting the nominal parameters at each magnitude of a candidate's "
                        "start profile, warm-started along the profile's ray (0: no re-fit)")
    d.add_argument("--drop-steps", type=int, default=8,
                   help="LM iterations re-fitting the nominal model from each candidate's fit with the candidate "
                        "removed (the null of its likelihood-ratio test)")
    d.add_argument("--pair-steps", type=int, default=40,
                   help="most LM iterations of a pair's fit (the test of a second effect); it stops once converged")
    _cycles_option(d)
    d.add_argument("--no-plots", action="store_true")
    d.add_argument("--screen-steps", type=int, default=3,
                   help="LM iterations, magnitude held, screening each start of a candidate's fit from the nominal "
                        "fit's start and the prior values")
    d.add_argument("--no-cold", action="store_true",
                   help="fit each candidate only warm-started from the nominal control fit, not also from the "
                        "nominal fit's start and the prior values")
    d.add_argument("--force", action="store_true", help="replace an existing report")
    d.set_defaults(func=cmd_diagnose)
    return p


def main(argv=None):
    import jax

    jax.config.update("jax_enable_x64", True)
    from .recording import RecordingError

    args = build_parser().parse_args(argv)
    from .batch import use_cpu_cores

    use_cpu_cores(args.cpu_devices)
    try:
        args.func(args)
    except (RecordingError, FileExistsError, FileNotFoundError) as e:
        print(f"kneeid {args.command}: error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:
        if isinstance(e.code, str):  # a user error raised as SystemExit("message")
            print(f"kneeid {args.command}: error: {e.code.removeprefix(f'kneeid {args.command}: ')}", file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt:
        print(f"kneeid {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
