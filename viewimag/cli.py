"""The ``viewimag`` command: one subcommand per stage of the pipeline."""

from __future__ import annotations

import argparse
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
                        policy=args.policy, resume=args.resume)
    try:
        collect(env_cfg, cfg, log=lambda line: print(line, flush=True))
    except KeyboardInterrupt:
        print(interrupted_message(cfg), file=sys.stderr)
        sys.exit(130)


def cmd_views(args: argparse.Namespace) -> None:
    from viewimag.analysis.views import views_figure

    if args.data:
        from viewimag.envs.dataset import MultiViewDataset

        with MultiViewDataset(args.data) as data:
            if not 0 <= args.episode < len(data):
                raise UserError(f"{args.data}: episode {args.episode} out of range (0..{len(data) - 1})")
            images = data.group(args.episode)["images"]
            if not 0 <= args.step < images.shape[0]:
                raise UserError(f"{args.data}: step {args.step} out of range (0..{images.shape[0] - 1})")
            frame, names = images[args.step], data.viewpoint_names
            title = f"{data.task}: {args.data}, episode {args.episode}, step {args.step}"
    else:
        from viewimag.envs.tasks import ViewEnv

        env_cfg = _env_config(args, views="22")
        env = ViewEnv(env_cfg)
        try:
            obs, _ = env.reset(seed=args.seed)
            frame, names = obs["images"], [v.name for v in env.viewpoints]
        finally:
            env.close()
        title = f"{env_cfg.task}: viewpoint set '{env_cfg.views}', reset seed {args.seed}"
    print(views_figure(frame, names, args.out, title))


def cmd_bench(args: argparse.Namespace) -> None:
    from viewimag.benchmarks import env as bench_env

    {"env": bench_env.main}[args.what](args)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="viewimag", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("collect", help="record multi-view episodes with a policy to an HDF5 dataset")
    _env_flags(p)
    p.add_argument("--out", required=True, help="output .h5 file")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--workers", type=int, default=2, help="parallel worker processes (default: 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy", default="random")
    p.add_argument("--resume", action="store_true", help="continue an interrupted collection or add episodes")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("views", help="a labelled picture of every viewpoint of a set for one state")
    _env_flags(p)
    p.add_argument("--out", required=True, help="output .png or .pdf")
    p.add_argument("--seed", type=int, default=0, help="reset seed of the state shown")
    p.add_argument("--data", help="show a step of this dataset instead of a fresh reset")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--step", type=int, default=0)
    p.set_defaults(func=cmd_views)

    p = sub.add_parser("bench", help="benchmarks that print a table against a baseline run alongside")
    p.add_argument("what", choices=["env"])
    p.add_argument("--steps", type=int, default=100, help="environment steps per measurement")
    p.add_argument("--episodes", type=int, default=4, help="episodes per parallel-collection measurement")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except UserError as e:
        print(f"viewimag {args.command}: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
