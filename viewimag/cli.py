"""The ``viewimag`` command: one subcommand per stage of the pipeline."""

from __future__ import annotations

import argparse
import importlib
import sys

from viewimag.errors import UserError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit code 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _env_flags(parser: argparse.ArgumentParser) -> None:
    from viewimag.config import add_flags
    from viewimag.envs.tasks import EnvConfig

    add_flags(parser.add_argument_group("environment"), EnvConfig)


def _env_config(args: argparse.Namespace, **defaults):
    from viewimag.config import from_args
    from viewimag.envs.tasks import EnvConfig

    cfg = from_args(EnvConfig, args)
    for key, value in defaults.items():
        if getattr(args, key, None) is None:
            setattr(cfg, key, value)
    cfg.validate()
    return cfg


def cmd_collect(args: argparse.Namespace) -> None:
    from viewimag.run.collect import CollectConfig, collect, interrupted_message

    env_cfg = _env_config(args)
    cfg = CollectConfig(out=args.out, episodes=args.episodes, workers=args.workers, seed=args.seed,
                        policy=args.policy, noise=args.noise, depth=args.depth, every=args.every, resume=args.resume)
    try:
        collect(env_cfg, cfg, log=lambda line: print(line, flush=True))
    except KeyboardInterrupt:
        print(interrupted_message(cfg), file=sys.stderr)
        sys.exit(130)


def cmd_views(args: argparse.Namespace) -> None:
    from viewimag.analysis.views import views_report

    env_cfg = None if args.data else _env_config(args, views="22")
    print(views_report(args.out, data=args.data, episode=args.episode, step=args.step, env_cfg=env_cfg, seed=args.seed))


def cmd_train_nerf(args: argparse.Namespace) -> None:
    from viewimag.config import apply_overrides
    from viewimag.run.presets import nerf_preset
    from viewimag.run.train_nerf import train_nerf

    cfg = apply_overrides(nerf_preset(args.preset), args.overrides)
    train_nerf(args.data, args.out, cfg, resume=args.resume, eval_data=args.eval_data,
               log=lambda line: print(line, flush=True))


def _synthesizer(args: argparse.Namespace):
    from viewimag.device import resolve_device
    from viewimag.synthesis import make_synthesizer
    from viewimag.synthesis.base import SynthesisConfig
    from viewimag.synthesis.nerf import load_model

    device = resolve_device(args.device, "--device")
    _, meta = load_model(args.checkpoint)  # the mean images and training views come with the NeRF
    options = {} if args.samples is None else {"samples": args.samples}
    print(f"{args.synthesizer} synthesizer on {device}", flush=True)
    return make_synthesizer(SynthesisConfig(args.synthesizer, args.checkpoint, options), device), meta


def _view_indices(data, names: list[str], flag: str) -> list[int]:
    """Indices of the named viewpoints of ``data``; an unknown name is a UserError naming ``flag``."""
    unknown = [n for n in names if n not in data.viewpoint_names]
    if unknown:
        raise UserError(f"{flag}: {data.path} has no viewpoint {unknown}; valid: {', '.join(data.viewpoint_names)}")
    return [data.viewpoint_names.index(n) for n in names]


def cmd_eval_nerf(args: argparse.Namespace) -> None:
    from viewimag.analysis import nerf_eval
    from viewimag.run.logger import provenance

    synth, meta = _synthesizer(args)
    with nerf_eval.open_eval_data(args.data, meta) as data:
        means, held_out = nerf_eval.baseline_means(meta, data)
        results = nerf_eval.evaluate(synth, data, means, args.real_view, args.stride, episodes=args.episodes,
                                     held_out_means=held_out)
    results.update(checkpoint=args.checkpoint, data=args.data, synthesizer=args.synthesizer,
                   samples=getattr(synth, "samples", None), provenance=provenance())
    print(nerf_eval.table(results))
    print(nerf_eval.write(results, args.out))


def cmd_nerf_figure(args: argparse.Namespace) -> None:
    from viewimag.analysis import nerf_eval
    from viewimag.analysis.views import imagined_rows, true_vs_imagined_figure

    synth, meta = _synthesizer(args)
    with nerf_eval.open_eval_data(args.data, meta) as data:
        names = data.viewpoint_names
        (real,) = _view_indices(data, [args.real_view], "--real-view")
        picks = _view_indices(data, args.views.split(","), "--views") if args.views else \
            [i for i in range(len(names)) if i != real][:: max(1, (len(names) - 1) // 4)][:4]
        rows = imagined_rows(synth, data, real, picks)
    given = "view and the proprioception" if meta.proprio_dim else "view alone"
    iterations = meta.extra.get("iterations")
    trained = f"\nby a NeRF of {iterations:,} iterations ({args.checkpoint})" if iterations else ""
    title = f"{meta.task}: true (top) and imagined from the {args.real_view} {given} (bottom){trained}"
    print(true_vs_imagined_figure(rows, [names[i] for i in picks], args.out, title))


def cmd_learning(args: argparse.Namespace) -> None:
    from viewimag.analysis.learning import report

    for path in report(args.runs, args.out):
        print(path)


def cmd_memory(args: argparse.Namespace) -> None:
    from viewimag.analysis.memory import report

    md, png = report(args.runs, args.out, args.since)
    print(md.read_text())
    print(png)


def cmd_presets(args: argparse.Namespace) -> None:
    from viewimag.run import presets

    print("train --preset NAME [--budget NAME] (key=value overrides on top)")
    for name in presets.PRESETS:
        print(f"  {name:<34} {presets.describe(name)}")
    print("\nwhat the -cpu presets change from the paper's DreamerV1 (Lift view-imagination; why: docs/agent.md)")
    for key, paper, cpu in presets.cpu_changes():
        print(f"  {key:<34} {paper!s:>10} -> {cpu}")
    print("\ntrain --budget NAME (sweep grids: budget: NAME), applied over the preset")
    for name, settings in presets.BUDGETS.items():
        print(f"  {name:<34} {', '.join(f'{k}={v}' for k, v in settings.items())}")
    print("\ntrain-nerf --preset NAME")
    for name in presets.NERF_PRESETS:
        print(f"  {name:<34} {presets.NERF_DESCRIPTIONS[name]}")


def cmd_smoke(args: argparse.Namespace) -> None:
    from viewimag.benchmarks import smoke

    smoke.main(args)


def _train_config(args: argparse.Namespace):
    """The preset, its budget and the overrides of a train or screen command line, in the process train runs in."""
    from viewimag.config import apply_overrides
    from viewimag.run.presets import preset
    from viewimag.run.process import apply_thread_limit, tune_glibc_for_training

    tune_glibc_for_training()
    apply_thread_limit()
    return apply_overrides(preset(args.preset, args.budget), args.overrides)


def cmd_train(args: argparse.Namespace) -> None:
    from viewimag.run.train import train

    cfg = _train_config(args)
    run = args.run or f"runs/{args.preset}-seed{cfg.seed}"
    try:
        out = train(run, cfg, log=lambda line: print(line, flush=True))
    except KeyboardInterrupt:
        print(f"viewimag train: interrupted; the same command resumes {run} from its last episode", file=sys.stderr)
        sys.exit(130)
    print(f"viewimag train: done; curve {out}/returns.png, logs {out}/metrics.jsonl and {out}/tb")


def cmd_screen(args: argparse.Namespace) -> None:
    from viewimag.run.screen import screen

    cfg = _train_config(args)
    screen(args.run or f"runs/screen/{args.preset}-seed{cfg.seed}", cfg, args.episodes,
           log=lambda line: print(line, flush=True))


def cmd_screen_table(args: argparse.Namespace) -> None:
    from viewimag.analysis.screens import report

    md, png = report(args.screens, args.reference, args.out)
    print(md.read_text())
    print(png)


def cmd_snapshots(args: argparse.Namespace) -> None:
    from viewimag.analysis.snapshots import report

    if args.episodes <= 0:
        raise UserError(f"--episodes {args.episodes}: must be positive")
    print(report(args.run, args.out, args.episodes, log=lambda line: print(line, flush=True)))


def cmd_eval(args: argparse.Namespace) -> None:
    from viewimag.run.evaluate import evaluate_to_file

    result, out = evaluate_to_file(args.run, args.episodes, args.policy, args.video, args.snapshot, args.out,
                                   log=lambda line: print(line, flush=True))
    print(f"return {result['return_mean']:.1f} ± {result['return_std']:.1f}, success {result['success_rate']:.0%} "
          f"over {args.episodes} episodes at env step {result['env_steps']:,}; {out}")


def cmd_export(args: argparse.Namespace) -> None:
    if (args.run is None) == (args.nerf is None):
        raise UserError("export takes one of --run (a training run) and --nerf (a NeRF checkpoint)")
    if args.nerf:
        from viewimag.synthesis.nerf.checkpoint import export_half

        path = export_half(args.nerf, args.out)
        print(f"{path} ({path.stat().st_size / 1e6:.1f} MB, fp16 weights): train takes synthesis.checkpoint={path}")
        return
    from viewimag.run.checkpoint import export_policy

    path = export_policy(args.run, args.out)
    print(f"{path} ({path.stat().st_size / 1e6:.1f} MB): eval, viewpoints and saliency take --run {args.out}")


def cmd_viewpoints(args: argparse.Namespace) -> None:
    from viewimag.analysis import viewpoints

    if args.choices:
        print(viewpoints.choices_report(args.run, args.out))
    elif args.signal:
        summary, png = viewpoints.signal_report(args.run, args.out)
        print("\n".join(f"{k:<28} {v:.3f}" for k, v in summary.items()))
        print(png)
    else:
        print(viewpoints.viewpoints_report(args.run, args.seed, args.states, args.out))


def cmd_sweep(args: argparse.Namespace) -> None:
    from viewimag.run.sweep import run_sweep

    failed = run_sweep(args.grid, args.overrides, args.seeds, args.out, args.only, args.list, args.backend,
                       args.workers, args.threads, args.address, args.cpus_per_trial, args.gpus_per_trial, args.poll,
                       log=lambda line: print(line, flush=True))
    if failed:
        print(f"viewimag sweep: {failed} run(s) failed; the same command retries them", file=sys.stderr)
        sys.exit(1)


def cmd_plot(args: argparse.Namespace) -> None:
    from viewimag.analysis.results import plot

    for line in plot(args.runs, args.out):
        print(line)


def cmd_saliency(args: argparse.Namespace) -> None:
    from pathlib import Path

    from viewimag.analysis.saliency import run_panel, saliency_figure

    panels = [run_panel(run, args.seed, args.states) for run in (args.baseline, args.run) if run]
    out = args.out or Path(args.run) / "saliency.png"
    print(saliency_figure(panels, out, "saliency of the actor's output (red) on each input view"))


def cmd_report(args: argparse.Namespace) -> None:
    from pathlib import Path

    from viewimag.analysis.report import build

    print(build(args.runs, args.out or Path(args.runs[0]) / "report.html"))


def cmd_visibility(args: argparse.Namespace) -> None:
    from viewimag.analysis.visibility import visibility_table

    if args.run:
        from viewimag.analysis.visibility import write_run_choices

        print(write_run_choices(args.run, args.episodes, args.out, log=lambda line: print(line, flush=True)))
        return
    env_cfg = _env_config(args)
    visibility_table(env_cfg, [s.strip() for s in args.sets.split(",")], args.policies.split(","), args.episodes,
                     args.stride, args.out, log=lambda line: print(line, flush=True))


def cmd_bench(args: argparse.Namespace) -> None:
    if args.what in TRAINING_BENCHES:
        from viewimag.run.process import tune_glibc_for_training

        tune_glibc_for_training()
    importlib.import_module(f"viewimag.benchmarks.{args.what}").main(args)


def build_parser(argv: list[str] = ()) -> argparse.ArgumentParser:
    parser = _Parser(prog="viewimag", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("collect", help="record multi-view episodes with a policy to an HDF5 dataset")
    _env_flags(p)
    p.add_argument("--out", required=True, help="output .h5 file")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--workers", type=int, default=2, help="parallel worker processes (default: 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy", default="random", help="random, expert (scripted: Lift, Door) or mixed (expert "
                   "with random actions mixed in; covers the whole task)")
    p.add_argument("--noise", type=float, default=0.1, help="std of the expert's action noise (default: 0.1)")
    p.add_argument("--depth", default="", help="comma-separated viewpoints whose depth images are recorded too "
                   "(e.g. front: train-nerf's depth_weight supervises with them)")
    p.add_argument("--every", type=int, default=1, help="render and record the observation of every k-th step "
                   "only (default: 1): k times the episodes, so more varied states, for the same rendering time")
    p.add_argument("--resume", action="store_true", help="continue an interrupted collection or add episodes")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("views", help="a labelled picture of every viewpoint of a set for one state")
    _env_flags(p)
    p.add_argument("--out", required=True, help="output .png or .pdf")
    p.add_argument("--seed", type=int, default=0, help="reset seed of the state shown")
    p.add_argument("--data", help="show a step of this dataset instead of a fresh reset")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--step", type=int, default=0, help="agent step of the episode (default: 0)")
    p.set_defaults(func=cmd_views)

    p = sub.add_parser("train-nerf", help="train the view synthesizer (a latent-conditioned NeRF) on a dataset")
    p.add_argument("--data", required=True, help="multi-view .h5 dataset (viewimag collect)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--preset", default="cpu",
                   help="cpu (with proprioception; 1 h on two AMX-BF16 cores, 1.8-3 h without) or paper-gpu")
    p.add_argument("--eval-data", help="held-out dataset for the TensorBoard pictures")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="e.g. iterations=2000 model.hidden=32")
    p.set_defaults(func=cmd_train_nerf)

    for name, func, help_ in (("eval-nerf", cmd_eval_nerf, "PSNR/SSIM of imagined views on held-out episodes"),
                              ("nerf-figure", cmd_nerf_figure, "true vs imagined views (the paper's Figure 2, left)")):
        p = sub.add_parser(name, help=help_)
        p.add_argument("--checkpoint", required=True, help="nerf.pt of a train-nerf run")
        p.add_argument("--data", required=True, help="held-out multi-view dataset (other seeds)")
        p.add_argument("--synthesizer", default="nerf", help="nerf, oracle, or package.module:Class")
        p.add_argument("--real-view", default="front")
        p.add_argument("--samples", type=int, help="nerf: workspace samples per ray (default: 1.25x as trained)")
        p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:1 ...")
        p.add_argument("--out", required=True, help=".json results" if name == "eval-nerf" else ".png or .pdf")
        if name == "eval-nerf":
            p.add_argument("--stride", type=int, default=5,
                           help="evaluate every k-th agent step (a multiple of collect --every)")
            p.add_argument("--episodes", type=int, help="evaluate the first N episodes (default: all)")
        else:
            p.add_argument("--views", help="four viewpoint names (default: spread over the set)")
        p.set_defaults(func=func)

    p = sub.add_parser("train", help="train a DreamerV1 agent (the single- and multi-view baselines)")
    p.add_argument("--preset", required=True, help="e.g. lift-single-front-cpu, door-multi-front-side")
    p.add_argument("--run", help="run directory (default: runs/<preset>-seed<seed>); an existing one resumes")
    p.add_argument("--budget", help="a named budget over the preset (viewimag presets lists them), e.g. tiny")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="e.g. seed=1 steps=50000 agent.precision=bf16")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("screen", help="a preset's prefill and world-model warm-up, then the model's KL and "
                       "per-view reconstruction error on held-out prefill episodes (resumes when rerun)")
    p.add_argument("--preset", required=True, help="a training preset (viewimag presets)")
    p.add_argument("--run", help="screen directory (default: runs/screen/<preset>-seed<seed>)")
    p.add_argument("--episodes", type=int, default=4, help="held-out prefill episodes scored")
    p.add_argument("--budget", help="a named budget over the preset, as for train")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="as for train")
    p.set_defaults(func=cmd_screen)

    p = sub.add_parser("screen-table", help="world-model screens side by side, as ratios to a reference screen")
    p.add_argument("--screens", nargs="+", required=True, help="screen directories (viewimag screen --run)")
    p.add_argument("--reference", required=True, help="the screen (a directory's name) the ratios are to")
    p.add_argument("--out", required=True, help="directory for screens.md, .json and .png")
    p.set_defaults(func=cmd_screen_table)

    p = sub.add_parser("snapshots", help="a run's snapshots side by side: greedy return, world model, critic and "
                       "imagined reward on fixed data (why an early policy is lost)")
    p.add_argument("--run", required=True, help="run directory trained with snapshots=true")
    p.add_argument("--out", required=True, help="directory for snapshots.json, .md and .png")
    p.add_argument("--episodes", type=int, default=8, help="greedy eval episodes per snapshot")
    p.set_defaults(func=cmd_snapshots)

    p = sub.add_parser("eval", help="test return and success of a training run's checkpoint")
    p.add_argument("--run", required=True, help="run directory of viewimag train")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--policy", default="agent", help="agent (the checkpoint's deterministic actor), or a baseline "
                   "on the same environment and episodes: random, zero (all-zero actions), expert, mixed")
    p.add_argument("--out", help="results .json (default: <run>/eval.json, <run>/eval-<policy>.json)")
    p.add_argument("--video", help="a .gif of the episodes (and beside it a .png of eight frames of each)")
    p.add_argument("--snapshot", type=int, metavar="STEP",
                   help="the agent the run kept at this env step (trained with snapshots=true) instead of its last")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("export", help="a training run's acting weights and config, a few MB, as a run directory; "
                                      "or a NeRF checkpoint with fp16 weights")
    p.add_argument("--run", help="run directory of viewimag train")
    p.add_argument("--nerf", help="a NeRF checkpoint (nerf.pt of train-nerf)")
    p.add_argument("--out", required=True, help="directory for config.yaml and checkpoint.pt; with --nerf, a .pt file")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("viewpoints", help="critic value of every candidate viewpoint for states of an episode")
    p.add_argument("--run", required=True, help="run directory of a vi-learn / vi-random training run")
    p.add_argument("--states", type=int, default=4, help="states of the episode shown")
    p.add_argument("--seed", type=int, default=0, help="which test episode")
    p.add_argument("--choices", action="store_true",
                   help="instead: the share of each viewpoint chosen per phase of training and the policy's entropy "
                        "and agreement with the critic, from metrics.jsonl (no checkpoint needed; <run>/choices.png)")
    p.add_argument("--signal", action="store_true",
                   help="instead: value learning's diagnostics over training (spread, gap, noise floor, argmax, "
                        "probe flips, visibility), from metrics.jsonl (<run>/value_signal.png and .json)")
    p.add_argument("--out", help=".png or .pdf (default: <run>/viewpoints.png, or <run>/choices.png)")
    p.set_defaults(func=cmd_viewpoints)

    p = sub.add_parser("sweep", help="every (preset x seed) run of a grid, locally or on a Ray cluster")
    p.add_argument("--grid", required=True, help="fig1-left, fig1-middle, fig1-right (+ -cpu), "
                   "fig1-door-cpu (middle + right), cpu-occluded or a .yaml grid")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--out", help="sweep directory (default: runs/<grid>)")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--workers", type=int, default=2, help="local: runs at a time (workers x threads <= cores)")
    p.add_argument("--threads", type=int, default=1, help="CPU threads per run")
    p.add_argument("--address", help="ray: address of an existing cluster (host:port, or auto)")
    p.add_argument("--cpus-per-trial", type=float, help="ray: CPUs reserved per run (default: --threads)")
    p.add_argument("--gpus-per-trial", type=float, default=0.0, help="ray: GPUs per run, fractions allowed")
    p.add_argument("--poll", type=float, default=30.0, help="seconds between progress lines")
    p.add_argument("--only", help="PRESET or PRESET:SEED, comma-separated: run only these of the grid's runs")
    p.add_argument("--list", action="store_true", help="print each run in the order the sweep runs them, with "
                   "its state (done, started, not started), and run nothing")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="for every run, e.g. synthesis.checkpoint=PATH")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("saliency", help="saliency of the actor on each input view, baseline and VI side by side")
    p.add_argument("--run", required=True, help="training run directory (e.g. vi-learn-3)")
    p.add_argument("--baseline", help="a baseline run shown beside it (e.g. single-front)")
    p.add_argument("--states", type=int, default=3, help="steps of a test episode shown")
    p.add_argument("--seed", type=int, default=0, help="which test episode")
    p.add_argument("--out", help=".png or .pdf (default: <run>/saliency.png)")
    p.set_defaults(func=cmd_saliency)

    p = sub.add_parser("plot", help="the paper's Figure 1 (one panel per sweep) and the results table; or "
                                    "train-nerf runs' held-out curves compared")
    p.add_argument("--runs", nargs="+", required=True,
                   help="sweep directories (viewimag sweep --out), or train-nerf run directories")
    p.add_argument("--out", help="figure path without suffix (default: <first sweep>/figure1, or <first "
                                 "run>/heldout_compare.png)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("report", help="one static HTML page: Figure 1, table, videos, saliency, viewpoint stats")
    p.add_argument("--runs", nargs="+", required=True, help="sweep directories")
    p.add_argument("--out", help=".html (default: <first sweep>/report.html)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("visibility", help="which viewpoints see the target object, state by state (a table)")
    _env_flags(p)
    p.add_argument("--sets", default="front,3,22", help="real views and candidate sets, comma-separated")
    p.add_argument("--policies", default="random,expert", help="policies whose episodes give the states")
    p.add_argument("--episodes", type=int, default=10, help="episodes per policy")
    p.add_argument("--stride", type=int, default=10, help="every stride-th step is a state")
    p.add_argument("--out", help="write the result as JSON (and the table as .md beside it)")
    p.add_argument("--run", help="instead: how often this view-imagination run's chosen viewpoint sees the target "
                   "in --episodes greedy test episodes, against the visibility oracle")
    p.set_defaults(func=cmd_visibility)

    p = sub.add_parser("learning", help="whether agents learn: every seed's test curve against the random policy, "
                       "saturation and critic bound (table and figure)")
    p.add_argument("--runs", nargs="+", required=True, help="training runs or sweep directories")
    p.add_argument("--out", required=True, help="directory for learning.md, learning.json and learning.png")
    p.set_defaults(func=cmd_learning)

    p = sub.add_parser("memory", help="whether memory stays flat: RSS besides the replay against updates, per "
                       "process of each run (table and figure)")
    p.add_argument("--runs", nargs="+", required=True, help="training runs or sweep directories")
    p.add_argument("--out", required=True, help="directory for memory.md and memory.png")
    p.add_argument("--since", type=int, default=300, help="updates from which a process's change counts")
    p.set_defaults(func=cmd_memory)

    p = sub.add_parser("presets", help="every preset of train and train-nerf, one line each")
    p.set_defaults(func=cmd_presets)

    p = sub.add_parser("smoke", help="every GPU-node path at a tiny size in minutes: a table, non-zero exit on failure")
    p.add_argument("--out", default="runs/smoke", help="working directory (data, runs, logs, smoke.md)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:1 ...")
    p.set_defaults(func=cmd_smoke)

    p = sub.add_parser("bench", help="benchmarks that print a table against a baseline run alongside")
    benches = p.add_subparsers(dest="what", required=True, metavar="{" + ",".join(BENCHES) + "}")
    for name, help_ in BENCHES.items():
        b = benches.add_parser(name, help=help_)
        if argv[:2] == ["bench", name]:  # its options are declared beside it: imported only when it runs
            importlib.import_module(f"viewimag.benchmarks.{name}").add_arguments(b)
    p.set_defaults(func=cmd_bench)
    return parser


JEMALLOC_COMMANDS = ("train-nerf", "bench", "eval")  # not train: see viewimag/run/process.py
TRAINING_BENCHES = ("agent", "vi")  # they time what train does, under train's allocator
# viewimag bench NAME: viewimag/benchmarks/NAME.py declares its options (add_arguments) beside its main
BENCHES = {"env": "environment steps/s, serial and in parallel collection",
           "nerf": "our renderer against the naive one: time, PSNR, peak memory",
           "agent": "seconds per training update at both sizes and precisions, acting rate",
           "vi": "view-imagination's costs per environment step and per update",
           "expert": "the scripted expert's success at several noise levels, against random"}


def main(argv: list[str] | None = None) -> None:
    args = build_parser(sys.argv[1:] if argv is None else list(argv)).parse_args(argv)
    if argv is None and args.command in JEMALLOC_COMMANDS and getattr(args, "what", None) not in TRAINING_BENCHES:
        from viewimag.run.process import reexec_with_jemalloc

        reexec_with_jemalloc(sys.argv[1:])
    try:
        args.func(args)
    except UserError as e:
        print(f"viewimag {args.command}: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
