"""The ``viewimag`` command: one subcommand per stage of the pipeline.

Each command's options and what it runs sit beside the work it does: the module named in ``COMMANDS`` has
``add_arguments(parser)`` and ``main(args)``, imported only when that command runs."""

from __future__ import annotations

import argparse
import importlib
import sys

from viewimag.errors import UserError

# name: (module, help), in the pipeline's order: env -> dataset -> synthesizer -> agent -> analysis.
COMMANDS = {
    "collect": ("viewimag.run.collect", "record multi-view episodes with a policy to an HDF5 dataset"),
    "views": ("viewimag.analysis.views", "a labelled picture of every viewpoint of a set for one state"),
    "train-nerf": ("viewimag.run.train_nerf", "train the view synthesizer (a latent-conditioned NeRF) on a dataset"),
    "eval-nerf": ("viewimag.analysis.nerf_eval", "PSNR/SSIM of imagined views on held-out episodes"),
    "nerf-figure": ("viewimag.analysis.nerf_figure", "true vs imagined views (the paper's Figure 2, left)"),
    "train": ("viewimag.run.train", "train a DreamerV1 agent (the single- and multi-view baselines)"),
    "screen": ("viewimag.run.screen", "a preset's prefill and world-model warm-up, then the model's KL and "
               "per-view reconstruction error on held-out prefill episodes (resumes when rerun)"),
    "screen-table": ("viewimag.analysis.screens", "world-model screens side by side, as ratios to a reference"),
    "snapshots": ("viewimag.analysis.snapshots", "a run's snapshots side by side: greedy return, world model, "
                  "critic and imagined reward on fixed data (why an early policy is lost)"),
    "eval": ("viewimag.run.evaluate", "test return and success of a training run's checkpoint"),
    "export": ("viewimag.run.checkpoint", "a training run's acting weights and config, a few MB, as a run "
               "directory; or a NeRF checkpoint with fp16 weights"),
    "viewpoints": ("viewimag.analysis.viewpoints", "critic value of every candidate viewpoint for states of an "
                   "episode; or π's choices, or value learning's diagnostics, over training"),
    "sweep": ("viewimag.run.sweep", "every (preset x seed) run of a grid, locally or on a Ray cluster"),
    "saliency": ("viewimag.analysis.saliency", "saliency of the actor on each input view, baseline and VI side by "
                 "side"),
    "plot": ("viewimag.analysis.results", "the paper's Figure 1 (one panel per sweep) and the results table; or "
             "train-nerf runs' held-out curves compared"),
    "report": ("viewimag.analysis.report", "one static HTML page: Figure 1, table, videos, saliency, viewpoint "
               "stats"),
    "visibility": ("viewimag.analysis.visibility", "which viewpoints see the target object, state by state (a "
                   "table)"),
    "learning": ("viewimag.analysis.learning", "whether agents learn: every seed's test curve against the random "
                 "policy, saturation and critic bound (table and figure)"),
    "memory": ("viewimag.analysis.memory", "whether memory stays flat: RSS besides the replay against updates, "
               "per process of each run (table and figure)"),
    "presets": ("viewimag.run.presets", "every preset of train and train-nerf, the -cpu changes and the budgets"),
    "smoke": ("viewimag.benchmarks.smoke", "every GPU-node path at a tiny size in minutes: a table, non-zero exit "
              "on failure"),
}
# viewimag bench NAME: benchmarks that print a table against a baseline run alongside
BENCHES = {name: (f"viewimag.benchmarks.{name}", help_) for name, help_ in {
    "env": "environment steps/s, serial and in parallel collection",
    "nerf": "our renderer against the naive one: time, PSNR, peak memory",
    "agent": "seconds per training update at both sizes and precisions, acting rate",
    "vi": "view-imagination's costs per environment step and per update",
    "expert": "the scripted expert's success at several noise levels, against random"}.items()}
JEMALLOC_COMMANDS = ("train-nerf", "bench", "eval")  # not train: see viewimag/run/process.py
TRAINING_BENCHES = ("agent", "vi")  # they time what train does, under train's allocator


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit code 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _add_commands(sub, commands: dict[str, tuple[str, str]], argv: list[str]) -> None:
    """A subparser per command; the one ``argv`` names gets its module's options and entry point."""
    for name, (module, help_) in commands.items():
        p = sub.add_parser(name, help=help_)
        if argv[:1] == [name]:
            command = importlib.import_module(module)
            command.add_arguments(p)
            p.set_defaults(func=command.main)


def build_parser(argv: list[str] = ()) -> argparse.ArgumentParser:
    """The parser of ``viewimag argv``: every command listed, the options of the one ``argv`` runs declared."""
    argv = list(argv)
    parser = _Parser(prog="viewimag", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_commands(sub, COMMANDS, argv)
    bench = sub.add_parser("bench", help="benchmarks that print a table against a baseline run alongside")
    benches = bench.add_subparsers(dest="what", required=True, metavar="{" + ",".join(BENCHES) + "}",
                                   parser_class=_Parser)
    _add_commands(benches, BENCHES, argv[1:] if argv[:1] == ["bench"] else [])
    return parser


def main(argv: list[str] | None = None) -> None:
    argv_given = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv_given).parse_args(argv_given)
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
