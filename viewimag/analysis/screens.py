"""World-model screens side by side (``viewimag screen`` wrote each): the posterior–prior KL and each view's
reconstruction error on held-out prefill episodes, as ratios to a reference screen (the fixed pair of real views,
say), in a table and a figure. ``viewimag screen-table --screens DIR... --reference NAME --out OUT``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import yaml

from viewimag.errors import UserError
from viewimag.plotting import pyplot, save
from viewimag.run.screen import SCREEN


def load(directories: list[str | Path]) -> dict[str, dict]:
    """{screen name (its directory's name): its screen.json with the settings that made it}."""
    out = {}
    for d in map(Path, directories):
        if not (d / SCREEN).exists():
            raise UserError(f"{d}: no {SCREEN} (viewimag screen writes it when the screen is done)")
        result = json.loads((d / SCREEN).read_text())
        cfg = yaml.safe_load((d / "config.yaml").read_text())
        starts = [json.loads(line) for line in (d / "provenance.jsonl").read_text().splitlines()]
        result["task"], result["views"] = cfg["env"]["task"], cfg["env"]["views"]
        vp = cfg["agent"]["viewpoint"]
        result["second_view"] = (f"{vp['candidates']} candidates, held {vp.get('hold', 1)}"
                                 if vp["mode"] != "none" else "fixed")
        result["prior_pose"] = cfg["agent"]["model"].get("prior_pose", False)
        result["commit"] = starts[0].get("commit", "?")
        out[d.name] = result
    return out


def second_view_loss(result: dict) -> float:
    """The reconstruction error of the step's second view (the imagined one, or the second real camera)."""
    losses = list(result["image_loss"].values())
    return losses[1] if len(losses) > 1 else float("nan")


def markdown(screens: dict[str, dict], reference: str) -> str:
    ref = screens[reference]
    lines = [f"World-model screens: KL and reconstruction error (summed squared error / 2 per image) of the warmed-up "
             f"world model on held-out prefill episodes; ratios to `{reference}`.", "",
             "| screen | views | second view | prior takes the pose | KL (nats) | KL ratio | first view | second view "
             "| second-view ratio | reward loss | held-out steps | wall min | commit |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in screens.items():
        if r["task"] != ref["task"]:
            continue
        first = list(r["image_loss"].values())[0]
        second = second_view_loss(r)
        seen = second == second  # one view: no second
        cells = (f"{second:.1f} | {second / second_view_loss(ref):.2f}×" if seen else "– | –")
        lines.append(f"| {name} | {r['views']} | {r['second_view']} | {'yes' if r['prior_pose'] else 'no'} "
                     f"| {r['kl']:.2f} ± {r['kl_ci95']:.2f} | {r['kl'] / ref['kl']:.2f}× | {first:.1f} "
                     f"| {cells} | {r['reward_loss']:.3f} | {r['held_out_steps']} "
                     f"| {r['wall_min']} | {r['commit'][:7]} |")
    lines += ["", "± : 1.96 standard errors over the held-out steps (steps of an episode are correlated: a floor)."]
    others = sorted({r["task"] for r in screens.values()} - {ref["task"]})
    if others:
        lines.append(f"Screens of {', '.join(others)} are left out of the ratios to `{reference}` ({ref['task']}).")
    seen = {name: r for name, r in screens.items() if "kl_top_sees" in r}
    if seen:
        lines += ["", "Does the information score of the warmed-up model (`agent.viewpoint.score=kl`) pick views "
                  "that see the target? Share of the held-out pool states in which the view seen sees it:", "",
                  "| screen | task | the KL's top candidate | uniform choice | best fixed candidate "
                  "| best candidate per state | states |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {name} | {r['task']} | {r['kl_top_sees']:.0%} | {r['uniform_sees']:.0%} "
                  f"| {r['best_fixed_sees']:.0%} | {r['best_per_state_sees']:.0%} | {r['target_states']} |"
                  for name, r in seen.items()]
    return "\n".join(lines) + "\n"


def figure(screens: dict[str, dict], reference: str, out: Path) -> Path:
    plt = pyplot()
    names = list(screens)
    fig, ax = plt.subplots(1, 2, figsize=(max(8, 1.3 * len(names) * 2), 3.8))
    ax[0].bar(names, [screens[n]["kl"] for n in names], yerr=[screens[n]["kl_ci95"] for n in names], capsize=3)
    ax[0].set_ylabel("posterior–prior KL (nats)")
    ax[0].axhline(1.5 * screens[reference]["kl"], color="gray", ls="--", lw=1, label=f"1.5 × {reference}")
    ax[1].bar(names, [second_view_loss(screens[n]) for n in names], color="tab:orange")
    ax[1].axhline(1.5 * second_view_loss(screens[reference]), color="gray", ls="--", lw=1,
                  label=f"1.5 × {reference}")
    ax[1].set_ylabel("second view's reconstruction error")
    for a in ax:
        a.tick_params(axis="x", rotation=30, labelsize=8)
        a.legend(fontsize=8)
    fig.suptitle("world-model screens on held-out prefill episodes", fontsize=10)
    fig.tight_layout()
    return save(fig, out)


def report(directories: list[str | Path], reference: str, out: str | Path) -> tuple[Path, Path]:
    screens = load(directories)
    if reference not in screens:
        raise UserError(f"--reference {reference}: not one of the screens ({', '.join(screens)})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "screens.json").write_text(json.dumps(screens, indent=1))
    md = out / "screens.md"
    md.write_text(markdown(screens, reference))
    return md, figure(screens, reference, out / "screens.png")


# The command line: ``viewimag screen-table``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--screens", nargs="+", required=True, help="screen directories (viewimag screen --run)")
    p.add_argument("--reference", required=True, help="the screen (a directory's name) the ratios are to")
    p.add_argument("--out", required=True, help="directory for screens.md, .json and .png")


def main(args: argparse.Namespace) -> None:
    md, png = report(args.screens, args.reference, args.out)
    print(md.read_text())
    print(png)
