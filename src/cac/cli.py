"""The ``cac`` command line."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

from cac.certificates.ccm import LOOPS
from cac.eval.banks import SPLITS

EXIT_USAGE = 2


def _print_json(data: dict[str, object] | list[dict[str, Any]]) -> None:
    print(json.dumps(data, allow_nan=False))


def cmd_systems(args: argparse.Namespace) -> int:
    import dataclasses

    from cac.systems import available_systems, make_system

    rows: list[dict[str, Any]] = []
    for name in available_systems():
        s = make_system(name)
        positions = [s.spec.state_names[i] for i in s.spec.position_idx]
        rows.append(
            {
                "name": name,
                "n": s.n,
                "m": s.m,
                "dt": s.dt,
                "horizon_s": s.spec.horizon,
                "steps": s.spec.steps,
                "state": list(s.spec.state_names),
                "control": list(s.spec.control_names),
                "positions": positions,
                # The nominal physical constants: the names ``--perturb NAME=factor`` scales.
                "constants": {
                    f.name: getattr(s.params, f.name) for f in dataclasses.fields(s.params)
                },
            }
        )
    if args.json:
        _print_json({"systems": rows})
        return 0
    print(f"{'system':<14}{'n':>3}{'m':>3}{'dt':>7}{'T (s)':>7}  state / control; constants")
    for r in rows:
        state, control = ", ".join(r["state"]), ", ".join(r["control"])
        constants = ", ".join(f"{k}={v:g}" for k, v in r["constants"].items()) or "none"
        print(
            f"{r['name']:<14}{r['n']:>3}{r['m']:>3}{r['dt']:>7}{r['horizon_s']:>7}  "
            f"[{state}] / [{control}]; {constants}"
        )
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from cac.eval.banks import make_bank
    from cac.eval.controllers import make_controller
    from cac.eval.scoring import score
    from cac.io import write_json
    from cac.systems import make_system

    system = make_system(args.system)
    controller = make_controller(args.controller, system)
    bank = make_bank(system, args.bank)
    out = Path(args.out)
    with _results_dir(out, args.force, "its tables and summary are replaced"):
        summary = {
            "system": system.name,
            "controller": args.controller,
            **score(
                system,
                controller,
                bank,
                out=out,
                title=f"{system.name}: {args.controller}",
                progress=not args.json,
            ),
            "out": str(out),
        }
        write_json(out / "summary.json", summary)
    if args.json:
        _print_json(summary)
    else:
        ci = summary["mauc_ci95"]
        ci_text = f" ± {ci:.3f}" if ci is not None else ""
        print(
            f"{system.name} / {args.controller} on the {args.bank} bank "
            f"({bank.episodes} episodes): MAUC {summary['mauc_mean']:.3f}{ci_text} (95% CI)"
        )
        _print_written(out)
    return 0


@contextmanager
def _results_dir(out: Path, force: bool, replaced: str) -> Iterator[None]:
    """Hold the writer's lock on ``out``, a directory for a command's results, once it is known
    to be neither a training run nor inside one, and empty unless ``force``. A directory this
    made is removed again if the command fails before writing into it."""
    from cac.algos.loop import holds_run_config
    from cac.rundir import RunLock, RunPaths, user_files

    for run in (out, out.parent):
        if holds_run_config(RunPaths.of(run)):
            where = "holds" if run == out else "is inside"
            raise ValueError(f"{out} {where} the training run {run}; choose an --out outside it")
    made = not out.exists()
    lock = RunLock(out).acquire()
    try:
        shown = user_files(out)
        if shown and not force:
            raise ValueError(
                f"{out} is not empty ({shown}); choose another --out, or pass --force ({replaced})"
            )
        yield
    except BaseException:
        lock.release()
        if made and not user_files(out):
            lock.path.unlink(missing_ok=True)
            with suppress(OSError):  # a temporary file left by a failed write stays
                out.rmdir()
        raise
    lock.release()


def _new_files(paths: list[Path], force: bool, flag: str = "--out") -> None:
    """Refuse to replace any of ``paths`` (the output files ``flag`` names) unless ``force``."""
    for path in paths:
        if path.is_dir():
            raise ValueError(f"{flag} {path} is a directory; give a file path")
        if path.exists() and not force:
            raise ValueError(f"{path} exists; choose another {flag}, or pass --force")


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from cac.sim.throughput import measure_throughput
    from cac.systems import make_system

    result = measure_throughput(
        make_system(args.system),
        args.envs,
        args.steps,
        seed=args.seed,
        threads=args.threads,
        progress=not args.json,
    )
    if args.json:
        _print_json(result.as_dict())
    else:
        print(
            f"{result.system}: {result.env_steps_per_s / 1e6:.2f} M env-steps/s "
            f"({result.num_envs} envs × {result.steps} steps in {result.seconds:.2f} s, "
            f"{result.threads} thread(s))"
        )
    return 0


def cmd_fit_dynamics(args: argparse.Namespace) -> int:
    from cac.algos.fit_dynamics import DynamicsConfig, fit_and_report, save_dynamics

    config = DynamicsConfig(
        system=args.system,
        seed=args.seed,
        steps=args.steps,
        train_transitions=args.transitions,
        heldout_transitions=max(1, args.transitions // 10),
    )
    out = Path(args.out)
    with _results_dir(out, args.force, "a model there is replaced"):
        result = fit_and_report(config, progress=not args.json)
        save_dynamics(out, config, result)
    m = dict(result.metrics, out=str(args.out))
    if args.json:
        _print_json(m)
    else:
        print(
            f"{m['system']}: held-out MSE {m['heldout_mse']:.4g}, relative error "
            f"{m['heldout_rel_error']:.3f}; uniform over X×U: MSE {m['uniform_mse']:.4g}, "
            f"relative error {m['uniform_rel_error']:.3f} "
            f"({m['train_seconds']:.0f} s training); saved to {args.out}"
        )
    return 0


def cmd_certify(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from cac.algos.fit_dynamics import load_dynamics
    from cac.certificates.fit import MetricFitConfig, fresh_metric
    from cac.certificates.metric import load_metric, save_metric
    from cac.experiments.certify import (
        FIT_BANK,
        FIT_STATES,
        certify,
        fit_to_controller,
        format_report,
        load_feedback_policy,
    )
    from cac.io import write_json
    from cac.systems import make_system, system_name

    fitting = args.fit_steps is not None
    if args.metric is None and not fitting:
        raise ValueError("give --metric, or --fit-steps to fit a fresh metric to the controller")
    for flag, given in (
        ("--fit-states", args.fit_states),
        ("--fit-lr", args.fit_lr),
        ("--fit-loop", args.fit_loop),
    ):
        if given is not None and not fitting:
            raise ValueError(f"{flag} sets the fit: give --fit-steps too")
    if args.save_metric is not None and not fitting:
        raise ValueError("--save-metric saves a fitted metric: give --fit-steps too")
    if args.force and args.save_metric is None and args.out is None:
        raise ValueError("--force lets --save-metric or --out replace a file: give one of them")
    for flag, given in (("--save-metric", args.save_metric), ("--out", args.out)):
        if given is not None:
            _new_files([Path(given)], args.force, flag)
    policy = None if args.policy is None else load_feedback_policy(args.policy)
    # A policy names its system as the run does (module:Class for a user's own robot).
    policy_system = None if policy is None else system_name(policy.config.system)
    cmg = None if args.metric is None else load_metric(args.metric)
    if args.dynamics is None:
        # A fit without --dynamics is a fit under the true system, which the report says.
        if args.metric is not None and not fitting:
            _check_true_model_run(Path(args.metric))
        name = cmg.config.system if cmg is not None else policy_system
        if name is None:
            raise ValueError("name the system: give --dynamics, --metric or --policy")
        learned = make_system(name)
    else:
        learned = load_dynamics(args.dynamics)
    given = [("dynamics", learned.name)] if args.dynamics is not None else []
    if cmg is not None:
        given.append(("metric", cmg.config.system))
    if policy_system is not None:
        given.append(("policy", policy_system))
    if len({system for _, system in given}) > 1:
        (first, system), *rest = given
        verb = "are" if first == "dynamics" else "is"
        raise ValueError(
            ", ".join([f"the {first} {verb} for {system}", *(f"the {w} for {n}" for w, n in rest)])
        )
    true = make_system(learned.name)
    lam = args.lam if args.lam is not None else _recorded_lam(args.metric, args.policy)
    fit = None
    if fitting:
        config = MetricFitConfig(
            steps=args.fit_steps,
            **({} if args.fit_lr is None else {"lr": args.fit_lr}),
            **({} if args.fit_loop is None else {"loop": args.fit_loop}),
        )
        states = FIT_STATES if args.fit_states is None else args.fit_states
        start = args.metric or "fresh"
        if cmg is None:
            cmg = fresh_metric(true, args.seed)
        fit = fit_to_controller(learned, true, cmg, policy, lam, config, states, args.seed)
        fit_record = {
            **asdict(fit),
            "bank": FIT_BANK,
            "model": "true system" if args.dynamics is None else str(args.dynamics),
            "start": start,
            "seed": args.seed,
            "lr": config.lr,
            "loop": config.loop,
        }
        if args.save_metric is not None:
            save_metric(args.save_metric, cmg, lam, {"fitted_to": args.policy, "fit": fit_record})
    assert cmg is not None  # loaded, or made for the fit
    report = certify(learned, true, cmg, policy, lam, args.samples, args.seed, args.episodes)
    report.update(
        dynamics="true system" if args.dynamics is None else str(args.dynamics),
        metric=args.metric if fit is None else args.save_metric or "fitted (not saved)",
        policy=args.policy,
    )
    if fit is not None:
        report["fit"] = {**fit_record, "saved_to": args.save_metric}
    if args.out:
        write_json(Path(args.out), report)
    if args.json:
        _print_json(report)
    else:
        print(format_report(report))
    return 0


def _check_true_model_run(path: Path) -> None:
    """Refuse to certify without ``--dynamics`` the metric of a run that planned with a learned
    model: its "learned" rows would be the true system's (a metric outside a run is the
    caller's to vouch for)."""
    from cac.algos.registry import algorithm_class
    from cac.rundir import RunPaths
    from cac.runs import load_run_config

    run = RunPaths.of(path.parent)
    if not run.config.is_file():
        return
    config = load_run_config(run.root)
    cls = algorithm_class(config.algo)
    if cls.fits_dynamics and not cls.uses_true_model(config):
        raise ValueError(
            f"{path} was trained on a learned model: pass --dynamics {run.dynamics} "
            "(only a run with cac.true_model is certified without it)"
        )


def _recorded_lam(metric: str | None, policy: str | None) -> float:
    """The contraction rate to certify at: the one the metric was trained at, as its file
    records it; else as a run's config gives it (C3M's own, CAC's otherwise; for a PPO run the
    rate CAC of its preset would use), the metric's run first (files saved before λ was
    recorded), then the policy's; else 0.5. A run's config that does not load is an error that
    names it."""
    from cac.certificates.metric import metric_lam
    from cac.rundir import RunPaths
    from cac.runs import load_run_config

    if metric is not None:
        recorded = metric_lam(metric)
        if recorded is not None:
            return recorded
    for source in (metric, policy):
        if source is None:
            continue
        run_dir = Path(source).parent
        if RunPaths.of(run_dir).config.is_file():
            config = load_run_config(run_dir)
            return (config.c3m if config.algo == "c3m" else config.cac).ccm.lam
    return 0.5


def cmd_train(args: argparse.Namespace) -> int:
    from cac.algos.loop import train
    from cac.algos.presets import check_read, parse_overrides, preset_config

    if args.seeds is not None:
        if args.seed is not None:
            raise ValueError("give --seed or --seeds, not both")
        return _train_seeds(args)
    overrides = parse_overrides(args.set)
    config = preset_config(args.algo, args.system, args.preset, args.seed or 0, **overrides)
    check_read([args.algo], [args.system], args.preset, overrides)
    summary = train(
        config,
        args.out,
        resume=args.resume,
        progress=not args.json,
        log=_log(args.json),
        force=args.force,
    )
    summary["out"] = str(args.out)
    if args.json:
        _print_json(summary)
    else:
        print(_summary_line(summary))
        print(
            f"{summary['env_steps']} env-steps in {summary['wall_seconds']:.0f} s; "
            f"run directory {args.out}"
        )
    return 0


def _train_seeds(args: argparse.Namespace) -> int:
    """``cac train --seeds A-B``: one process, one run directory ``OUT/seedS`` per seed."""
    from cac.algos.loop import train_seeds
    from cac.algos.presets import check_read, parse_overrides, preset_config

    overrides = parse_overrides(args.set)
    configs = [
        preset_config(args.algo, args.system, args.preset, s, **overrides) for s in args.seeds
    ]
    check_read([args.algo], [args.system], args.preset, overrides)
    outs = [Path(args.out) / f"seed{s}" for s in args.seeds]
    summaries = train_seeds(
        configs,
        outs,
        resume=args.resume,
        progress=not args.json,
        log=_log(args.json),
        force=args.force,
    )
    for summary, out in zip(summaries, outs, strict=True):
        summary["out"] = str(out)
    if args.json:
        _print_json(summaries)
        return 0
    for summary in summaries:
        print(_summary_line(summary))
    print(
        f"{len(summaries)} seeds, {sum(s['env_steps'] for s in summaries)} env-steps in "
        f"{max(s['wall_seconds'] for s in summaries):.1f} s; run directories {args.out}/seed*"
    )
    return 0


def _seed_list(text: str) -> list[int]:
    """``0-9``, ``0,2,5`` or ``0-3,7``: distinct seeds in the order given."""
    seeds: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        low, _, high = part.partition("-")
        try:
            first = _seed(low)
            last = _seed(high) if high else first
        except argparse.ArgumentTypeError as e:
            raise argparse.ArgumentTypeError(f"seeds {text!r}: {e}") from None
        if last < first:
            raise argparse.ArgumentTypeError(f"seeds {text!r}: {part} is an empty range")
        seeds += [s for s in range(first, last + 1) if s not in seeds]
    return seeds


def cmd_config(args: argparse.Namespace) -> int:
    from cac.algos.config import describe_config, to_dict
    from cac.algos.presets import check_read, parse_overrides, preset_config

    overrides = parse_overrides(args.set)
    config = preset_config(args.algo, args.system, args.preset, args.seed or 0, **overrides)
    check_read([args.algo], [args.system], args.preset, overrides)
    fields = describe_config(config)
    if args.json:
        _print_json({"config": to_dict(config), "fields": [f._asdict() for f in fields]})
        return 0
    # Values are printed as JSON, the form --set KEY=VALUE reads back.
    rows = [(f.key, json.dumps(f.value), f.type, f.description) for f in fields]
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    print(
        f"# {config.system} / {config.algo}, preset {config.preset}, seed {config.seed}; "
        "change a key with --set KEY=VALUE"
    )
    for key, value, kind, description in rows:
        print(
            f"{key:<{widths[0]}}  {value:<{widths[1]}}  {kind:<{widths[2]}}  {description}".rstrip()
        )
    return 0


def _log(quiet: bool):
    def log(message: str) -> None:
        if not quiet:
            print(message, file=sys.stderr)

    return log


def _summary_line(summary: dict[str, object], perturbed: str = "") -> str:
    """One line of a summary; ``perturbed``: the perturbation's canonical spelling, if any."""
    ci = summary["mauc_ci95"]
    ci_text = f" ± {ci:.3f}" if ci is not None else ""
    plant = f", perturbed {perturbed}" if perturbed else ""
    return (
        f"{summary['system']} / {summary['algo']} (seed {summary['seed']}) on the "
        f"{summary['bank']} bank{plant}: MAUC {summary['mauc_mean']:.3f}{ci_text} (95% CI over "
        f"{summary['episodes']} episodes), {summary['inference_ms']:.3f} ms per step"
    )


def cmd_eval(args: argparse.Namespace) -> int:
    from cac.eval.perturb import parse_perturbation
    from cac.runs import evaluate_run

    perturbation = parse_perturbation(args.perturb) if args.perturb else None
    summary = evaluate_run(args.run, args.bank, write=True, perturbation=perturbation)
    if args.json:
        _print_json(summary)
    else:
        print(_summary_line(summary, perturbation.spec() if perturbation else ""))
        _print_written(Path(summary["out"]))
    return 0


def _print_written(out: Path) -> None:
    from cac.eval.harness import CURVE_TABLE, TRAJECTORY_TABLE

    tables = ("episodes.csv", "steps.csv", CURVE_TABLE, TRAJECTORY_TABLE)
    names = (*tables, "tracking.png", "summary.json")
    print("wrote " + ", ".join(str(out / name) for name in names))


def cmd_sweep(args: argparse.Namespace) -> int:
    from cac.algos.presets import check_read, parse_overrides
    from cac.experiments.sweep import plan, run_sweep

    systems, algos, overrides = _names(args.systems), _names(args.algos), parse_overrides(args.set)
    jobs = plan(systems, algos, range(args.seeds), args.preset, args.out, overrides)
    check_read(algos, systems, args.preset, overrides)
    results = run_sweep(
        jobs,
        args.out,
        args.backend,
        args.workers,
        args.address,
        progress=not args.json,
        force=args.force,
        together=args.seeds_together,
        reuse=args.reuse,
    )
    failed = [r for r in results if r["status"] == "failed"]
    counts = {status: sum(r["status"] == status for r in results) for status in _STATUSES}
    if args.json:
        _print_json({"jobs": len(jobs), **counts, "failed_jobs": failed, "out": str(args.out)})
    else:
        print(", ".join(f"{v} {k}" for k, v in counts.items()) + f"; summary {args.out}/sweep.json")
        for r in failed:
            print(f"FAILED {r['system']} / {r['method']} / seed {r['seed']}: {r['error']}")
    return 1 if failed else 0


_STATUSES = ("done", "resumed", "skipped", "failed")


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ValueError("give at least one name (comma-separated)")
    return names


def _print_table_result(result: dict[str, Any], as_json: bool) -> int:
    """Print a result holding a Markdown ``table`` and the ``files`` written (or its JSON)."""
    if as_json:
        _print_json(result)
    else:
        print(result["table"])
        print(f"wrote {', '.join(result['files'])}")
    return 0


def cmd_robustness(args: argparse.Namespace) -> int:
    from cac.experiments.robustness import robustness_sweep

    try:
        levels = [float(v) for v in _names(args.levels)]
    except ValueError:
        raise ValueError(
            f"--levels takes numbers separated by commas, got {args.levels!r}"
        ) from None
    with _results_dir(Path(args.out), args.force, "its table and figure are replaced"):
        result = robustness_sweep(args.runs, args.vary, levels, args.out, args.base or "")
    return _print_table_result(result, args.json)


def cmd_export(args: argparse.Namespace) -> int:
    from cac.deploy.export import export_run, metadata_path

    _new_files([Path(args.out), metadata_path(args.out)], args.force)
    result = export_run(args.run, args.out, args.format)
    if args.json:
        _print_json(result)
    else:
        what = f"{result['system']}, {result['algo']}"
        print(f"wrote {result['model']} and {result['metadata']} ({what})")
    return 0


def cmd_reference(args: argparse.Namespace) -> int:
    import torch

    from cac.eval.banks import make_bank
    from cac.ros2.reference import ReferenceFile, save_reference
    from cac.sim.references import pattern_references
    from cac.systems import make_system

    system = make_system(args.system)
    if args.pattern:
        refs = pattern_references(system, args.pattern, 1, torch.Generator().manual_seed(args.seed))
        index = 0
    else:
        refs = make_bank(system, args.bank).references
        index = args.index
        if not 0 <= index < refs.size:
            raise ValueError(f"--index must lie in [0, {refs.size}), got {index}")
    length = int(refs.length[index])
    ref = ReferenceFile(
        system.name, system.dt, refs.x[index, : length + 1].numpy(), refs.u[index, :length].numpy()
    )
    _new_files([Path(args.out)], args.force)
    path = save_reference(args.out, ref)
    print(f"wrote {path}: {length} steps of {system.name} (dt {system.dt} s)")
    return 0


def cmd_sim2real(args: argparse.Namespace) -> int:
    from cac.experiments.sim2real import sim_to_real

    with _results_dir(Path(args.out), args.force, "its tables and figure are replaced"):
        result = sim_to_real(args.runs, args.out, args.draws, args.pattern, args.seed)
    return _print_table_result(result, args.json)


def cmd_report(args: argparse.Namespace) -> int:
    from cac.experiments.report import build_report

    with _results_dir(Path(args.out), args.force, "the report is replaced"):
        result = build_report(args.runs, args.out, args.complete, progress=not args.json)
    if args.json:
        _print_json(result)
    else:
        print(f"report of {result['runs']} runs in {args.out}: " + ", ".join(result["files"]))
        if result["unfinished"]:
            print(f"left out {len(result['unfinished'])} unfinished runs")
        for path, why in result["not_completed"].items():
            print(f"not completed (left out of the figures): {path}: {why}")
    return 0


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be at least 0, got {value}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return value


def _seed(text: str) -> int:
    from cac.sim.tracking import check_seed

    try:
        return check_seed(int(text))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


_EXAMPLES = """\
examples:
  cac systems                                              the robots, their states and constants
  cac simulate --system car --out runs/car-open-loop       score the reference control alone
  cac config --system car --algo cac --preset quick        every config key, its value and meaning
  cac train --system car --algo cac --preset smoke --out runs/car-smoke
  cac train --system pvtol --algo ppo --seed 1 --set ppo.num_envs=128 --out runs/pvtol-ppo
  cac eval runs/car-smoke --bank validation
  cac sweep --systems car,pvtol --algos cac,ppo --seeds 3 --preset quick --out sweeps/quick
  cac report sweeps/quick --out report

Each command has its own help: cac COMMAND --help.
"""


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the line breaks of descriptions and epilogs; names each option's default.

    Unlike ``ArgumentDefaultsHelpFormatter``, defaults that say nothing (None, False, an
    empty list) are left out.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        silent = (
            default is None or default is False or default == [] or default is argparse.SUPPRESS
        )
        if action.option_strings and not silent and "%(default)" not in text:
            text += " (default: %(default)s)"
        return text


class _Parser(argparse.ArgumentParser):
    """A subcommand's parser, with the help layout of the ``cac`` parser."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)


def _system_choices() -> str:
    from cac.systems import available_systems

    return f"{', '.join(available_systems())}, or module:Class for your own"


def _train_description() -> str:
    from cac.algos import presets
    from cac.algos.registry import algorithm_names

    intro = (
        f"Train any registered algorithm ({', '.join(algorithm_names())}) on a system into a\n"
        "resumable run directory: config.json, metrics.csv, checkpoints, the best controller\n"
        "and its test-bank evaluation. `cac config` prints every key that --set accepts."
    )
    return f"{intro}\n\n{(presets.__doc__ or '').replace('``', '').strip()}"


def _add_config_options(
    p: argparse.ArgumentParser, system_help: str, set_help: str, system_required: bool
) -> None:
    """The options that resolve a run's config, shared by ``cac train`` and ``cac config``."""
    from cac.algos.presets import PRESETS
    from cac.algos.registry import algorithm_names

    if system_required:
        p.add_argument("--system", required=True, help=system_help)
    else:
        p.add_argument("--system", default="car", help=system_help)
    p.add_argument(
        "--algo",
        default="cac",
        help=f"algorithm: {', '.join(algorithm_names())}, or your own class as module:Class",
    )
    p.add_argument("--preset", choices=PRESETS, default="quick", help="budget and batch shape")
    p.add_argument(
        "--seed", type=_seed, default=None, help="random seed, a non-negative integer (default: 0)"
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)


def build_parser() -> argparse.ArgumentParser:
    from cac import __version__
    from cac.algos.methods import METHODS
    from cac.algos.presets import PRESETS
    from cac.experiments.sweep import BACKENDS
    from cac.sim.references import TURTLEBOT_PATTERNS

    parser = argparse.ArgumentParser(
        prog="cac",
        description="Contraction Actor-Critic: train, evaluate, sweep, certify and export "
        "path-tracking controllers.",
        epilog=_EXAMPLES,
        formatter_class=_HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"cac {__version__}")
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_Parser
    )

    seed_help = "random seed, a non-negative integer"
    set_help = (
        "override a config field, e.g. --set ppo.num_envs=128 (repeatable; `cac config` "
        "lists the keys)"
    )
    system_help = f"robot: {_system_choices()}"
    patterns = ", ".join(TURTLEBOT_PATTERNS)

    p = sub.add_parser("systems", help="list the systems, their dimensions and physical constants")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_systems)

    from cac.eval.controllers import builtin_controllers

    p = sub.add_parser("simulate", help="run a controller on an evaluation bank")
    p.add_argument("--system", required=True, help=system_help)
    p.add_argument(
        "--controller",
        default="open-loop",
        metavar="NAME|MODULE:FACTORY",
        help=f"a built-in ({', '.join(builtin_controllers())}), or your own: FACTORY(system) "
        "in MODULE returns a controller, obs -> δu (N, m) (default: %(default)s)",
    )
    p.add_argument("--bank", choices=SPLITS, default="test", help="evaluation bank")
    p.add_argument("--out", required=True, help="directory for the tables, plot and summary")
    p.add_argument(
        "--force",
        action="store_true",
        help="write into an --out directory that holds files (its tables and summary are "
        "replaced; never a training run's directory)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("bench-sim", help="measure simulated env-steps per second")
    p.add_argument("--system", required=True, help=system_help)
    p.add_argument("--envs", type=_positive_int, default=4096, help="environments stepped together")
    p.add_argument("--steps", type=_positive_int, default=500, help="steps of every environment")
    p.add_argument("--threads", type=_positive_int, default=1, help="torch intra-op threads")
    p.add_argument("--seed", type=_seed, default=0, help=seed_help)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bench_sim)

    p = sub.add_parser("fit-dynamics", help="learn f̂, B̂ from simulator transitions")
    p.add_argument("--system", required=True, help=system_help)
    p.add_argument("--out", required=True, help="directory for model.pt, config and metrics")
    p.add_argument("--seed", type=_seed, default=0, help=seed_help)
    p.add_argument("--steps", type=_positive_int, default=4000, help="gradient steps")
    p.add_argument(
        "--transitions",
        type=_positive_int,
        default=200_000,
        help="training transitions (a tenth as many more are held out)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="write into an --out directory that holds files (a model there is replaced; "
        "never a training run's directory)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_fit_dynamics)

    p = sub.add_parser("certify", help="check the CCM conditions of a metric on held-out states")
    p.add_argument(
        "--dynamics",
        help="directory written by fit-dynamics (a run's dynamics/); without it the true "
        "system of the metric (or of the policy) stands in for the learned model: for a run "
        "with cac.true_model, a metric outside any run, or a fit under the true system",
    )
    p.add_argument(
        "--metric",
        help="metric checkpoint (metric.pt); may be left out with --fit-steps (a fresh metric)",
    )
    p.add_argument("--policy", help="a run's policy.pt (PPO, CAC or C3M); without it δu = 0")
    p.add_argument(
        "--lam",
        type=_positive_float,
        help="contraction rate λ > 0 (default: the λ the metric was trained at, as "
        "metric.pt records it; else the config.json of the metric's run, then of the policy's "
        "run; else 0.5)",
    )
    p.add_argument("--samples", type=_positive_int, default=2048, help="states per set")
    p.add_argument("--seed", type=_seed, default=0, help="random seed of the sampled states")
    p.add_argument(
        "--episodes",
        type=_non_negative_int,
        default=100,
        help="whole test-bank episodes (one per reference) over which the contraction the "
        "loop realises is measured, Euclidean and in the metric (0: none)",
    )
    p.add_argument(
        "--fit-steps",
        type=_positive_int,
        help="first fit the metric (--metric, or a fresh one) to the frozen controller: this "
        "many Adam steps on C_M ≺ 0 under the model certified with (--dynamics, else the true "
        "system), on states it visits on the validation bank (a fresh metric's weights, the "
        "states and the minibatches drawn from --seed)",
    )
    p.add_argument(
        "--fit-states",
        type=_positive_int,
        help="visited validation-bank states the fit uses (default: 8192)",
    )
    p.add_argument(
        "--fit-lr", type=_positive_float, help="the fit's Adam learning rate (default: 1e-3)"
    )
    p.add_argument(
        "--fit-loop",
        choices=LOOPS,
        help="the closed loop the metric is fitted to: smooth (the policy's unclipped u and "
        "gain, Eq. 3) or applied (u clipped to U, no gain on a saturated input; default: smooth)",
    )
    p.add_argument("--save-metric", help="write the fitted metric to this file")
    p.add_argument(
        "--force", action="store_true", help="let --save-metric and --out replace their files"
    )
    p.add_argument("--out", help="also write the report as JSON to this file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_certify)

    p = sub.add_parser(
        "config",
        help="print a run's resolved config: every key, its value, type and meaning",
        description="Print the config that `cac train` runs with the same options (its "
        "config.json):\nevery key as --set names it, its value, its type and what it means.",
    )
    _add_config_options(p, system_help, set_help, system_required=False)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_config)

    p = sub.add_parser(
        "train",
        help="train any registered algorithm; resumable run directory",
        description=_train_description(),
    )
    _add_config_options(p, system_help, set_help, system_required=True)
    p.add_argument(
        "--seeds",
        type=_seed_list,
        metavar="SEEDS",
        help="train several seeds in one process as one batch, e.g. 0-9 or 0,3,5; each gets "
        "its own run directory OUT/seedS (instead of --seed)",
    )
    p.add_argument("--out", required=True, help="run directory (with --seeds: their parent)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument(
        "--force",
        action="store_true",
        help="write into an --out directory that holds other files (never one holding a run)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "eval",
        help="evaluate a run's best policy on a bank; tables, plot and summary go to "
        "RUN/eval-BANK/ (perturbed: RUN/eval-BANK-perturbed-SPEC/)",
    )
    p.add_argument("run", help="run directory written by cac train")
    p.add_argument("--bank", choices=SPLITS, default="test", help="evaluation bank")
    p.add_argument(
        "--perturb",
        metavar="SPEC",
        help="perturb the plant, e.g. disturbance=0.1,kind=sinusoid,mass=1.2,noise=0.05,delay=2",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("sweep", help="train every (system, method, seed); resumable")
    p.add_argument(
        "--systems",
        required=True,
        help=f"comma-separated, e.g. car,pvtol; each one of: {_system_choices()}",
    )
    p.add_argument(
        "--algos",
        required=True,
        help=f"comma-separated methods: {', '.join(METHODS)}, or an algorithm as module:Class",
    )
    p.add_argument("--seeds", type=_positive_int, default=10, help="seeds 0 … N−1")
    p.add_argument("--preset", choices=PRESETS, default="quick", help="preset (see cac train -h)")
    p.add_argument("--out", required=True, help="sweep directory (runs/ and sweep.json)")
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="local",
        help="local: a process pool on this machine; ray: a Ray cluster",
    )
    p.add_argument("--workers", type=_positive_int, default=2, help="parallel processes")
    p.add_argument(
        "--seeds-together",
        type=_positive_int,
        metavar="K",
        help="seeds of one (system, method) each process trains as one batch (default: for "
        "minibatches of at most 1024, where it pays, as many as keep every worker busy, at "
        "most 10; else 1)",
    )
    p.add_argument("--address", help="Ray cluster address (ray backend; default: a local Ray)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=set_help,
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="move aside runs whose config differs from the job's (DIR.replaced-K) and retrain",
    )
    p.add_argument(
        "--reuse",
        metavar="SWEEP",
        help="first copy in the finished runs of another sweep that have a job's (system, "
        "method, seed) and config, instead of training them again",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("robustness", help="MAUC against perturbation level for several runs")
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--out", required=True, help="directory for the table and the figure")
    p.add_argument(
        "--force", action="store_true", help="replace the table and figure in a non-empty --out"
    )
    p.add_argument(
        "--vary",
        required=True,
        help="disturbance, noise, delay (of the feedback δu), command_delay (of the whole u), "
        "or a constant as param:NAME (levels are factors)",
    )
    p.add_argument("--levels", required=True, help="comma-separated levels, e.g. 0,0.1,0.2")
    p.add_argument("--base", help="perturbation held fixed at every level, e.g. kind=sinusoid")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_robustness)

    p = sub.add_parser("export", help="export a run's controller as ONNX + metadata JSON")
    p.add_argument("run", help="run directory of a learned controller (cac, ppo, c3m)")
    p.add_argument("--format", default="onnx", choices=["onnx"], help="model file format")
    p.add_argument("--out", required=True, help="the .onnx file (metadata goes to FILE.json)")
    p.add_argument(
        "--force", action="store_true", help="replace an existing --out and its metadata"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("reference", help="write a reference trajectory (NPZ or CSV) to deploy")
    p.add_argument("--system", required=True, help=system_help)
    p.add_argument("--out", required=True, help=".npz, or any other name for CSV")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--bank", choices=SPLITS, default="test", help="take a bank reference")
    p.add_argument("--index", type=int, default=0, help="which reference of the bank")
    p.add_argument("--pattern", help=f"TurtleBot hand-made pattern instead: {patterns}")
    p.add_argument("--seed", type=_seed, default=0, help="start state of a pattern reference")
    p.set_defaults(func=cmd_reference)

    p = sub.add_parser("sim2real", help="TurtleBot3 sim-to-real protocol on drawn real robots")
    p.add_argument("runs", nargs="+", help="turtlebot run directories (e.g. cac, c3m, ppo)")
    p.add_argument("--out", required=True, help="directory for sim2real.csv, .md and .png")
    p.add_argument(
        "--force", action="store_true", help="replace the tables and figure in a non-empty --out"
    )
    p.add_argument("--draws", type=_positive_int, default=10, help="real-robot draws")
    p.add_argument("--pattern", default="sine", help=f"hand-made reference pattern: {patterns}")
    p.add_argument(
        "--seed", type=_seed, default=0, help="random seed of the drawn robots and the start"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_sim2real)

    p = sub.add_parser("report", help="Table 1 and Figures 2 and 6 from run directories")
    p.add_argument(
        "runs", nargs="+", help="sweep directories (or any directories holding runs), pooled"
    )
    p.add_argument("--out", required=True, help="report directory")
    p.add_argument("--force", action="store_true", help="replace the report in a non-empty --out")
    p.add_argument(
        "--complete",
        action="store_true",
        help="first write the figures' tables (test/curve.csv, test/trajectory.csv) of runs "
        "scored before they existed, from a re-evaluation checked against test/episodes.csv",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_report)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, RuntimeError, OSError) as e:
        print(f"cac {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
