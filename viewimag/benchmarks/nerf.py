"""Synthesis benchmark: our NeRF renderer beside the textbook renderer of the same network.

Prints milliseconds per 64×64 view for one view and for the 22 candidates of one state batched,
PSNR against the true images of held-out states (from the real view alone), and peak memory; our
renderer in fp32 with its default workspace samples per ray and with the count the model trained with,
and, where ``precision=auto`` chooses it (a CPU or GPU with bf16 units), under bf16 autocast; the naive
one in fp32.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from viewimag.device import resolve_device
from viewimag.envs.dataset import MultiViewDataset
from viewimag.errors import UserError
from viewimag.synthesis.base import Scene, SynthesisConfig
from viewimag.synthesis.metrics import psnr
from viewimag.synthesis.nerf import NerfSynthesizer, full_image_rays


def _peak_reset(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    else:
        Path("/proc/self/clear_refs").write_text("5")  # Linux: reset the peak resident set size


def _peak_mib(device: torch.device) -> float:
    """Peak CUDA memory allocated on a GPU, else the process's peak resident set size (MiB)."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``viewimag bench nerf``'s options."""
    parser.add_argument("--checkpoint", required=True, help="nerf.pt of a train-nerf run")
    parser.add_argument("--data", required=True, help="held-out dataset to measure PSNR on")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes of our renderer (the median counts)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:1 ...")


def main(args: argparse.Namespace) -> None:
    if args.repeats < 1:
        raise UserError(f"--repeats {args.repeats}: at least one timed pass")
    device = resolve_device(args.device, "--device")
    synth = NerfSynthesizer(SynthesisConfig("nerf", args.checkpoint, {"precision": "fp32"}), device)
    synth_auto = NerfSynthesizer(SynthesisConfig("nerf", args.checkpoint), device)  # the default, precision=auto
    trained = synth.meta.config.workspace_samples  # the default renders with more samples than it trained with
    synth_trained = NerfSynthesizer(SynthesisConfig("nerf", args.checkpoint, {"precision": "fp32", "samples": trained}),
                                    device)
    model, size, samples = synth.model, synth.meta.image_size, synth.samples
    with MultiViewDataset(args.data) as data:
        names = data.viewpoint_names
        real = names.index("front") if "front" in names else 0
        targets = [i for i in range(len(names)) if i != real]
        states = []
        for e in range(len(data)):
            g = data.group(e)
            for t in (g["images"].shape[0] // 3, 2 * g["images"].shape[0] // 3):
                states.append((g["images"][t], g["c2w"][()], g["intrinsics"][()], g["proprio"][t]))
        vps = [data.viewpoints[i] for i in targets]
    states = states[:4]

    def scene(images, c2w, K, proprio):
        return Scene(torch.from_numpy(images[None, real:real + 1]), torch.from_numpy(c2w[None, real:real + 1]).float(),
                     torch.from_numpy(K[None, real:real + 1]).float(), proprio=torch.from_numpy(proprio[None]))

    def ours(synth):
        return lambda state, views: synth.synthesize(scene(*state), views)[0].cpu().float() / 255

    @torch.no_grad()
    def naive(state, views):
        sc = scene(*state)
        latent = model.encode(sc.images.to(device), sc.c2w.to(device), sc.K.to(device), None, sc.proprio.to(device))
        c2w, K = synth.target_cameras(views)
        o, d = full_image_rays(c2w, K, size, size)
        o, d = o.reshape(1, -1, 3), d.reshape(1, -1, 3)
        out = torch.cat([model.render_naive(latent, o[:, i:i + 4096], d[:, i:i + 4096])
                         for i in range(0, o.shape[1], 4096)], 1)
        return out.view(len(views), size, size, 3).clamp(0, 1).cpu()

    rows = []
    renderers = [(f"ours {samples}, fp32", ours(synth)), (f"ours {trained}, fp32", ours(synth_trained)),
                 ("naive, fp32", naive)]
    if synth_auto.precision == "bf16":
        renderers.insert(1, (f"ours {samples}, bf16", ours(synth_auto)))

    def timed(render, views, passes: int) -> tuple[float, list[torch.Tensor]]:
        """Median ms per state over ``passes`` passes over the states, and the last pass's images."""
        times = []
        for _ in range(passes):
            start = time.perf_counter()
            preds = [render(state, views) for state in states]
            times.append(1000 * (time.perf_counter() - start) / len(states))
        return statistics.median(times), preds

    for name, render in renderers:
        render(states[0], vps[:1])  # warm up (and build the candidate set's cached rays)
        render(states[0], vps)
        _peak_reset(device)
        passes = 1 if name.startswith("naive") else args.repeats  # the naive one is ~50x slower: noise is small
        one, _ = timed(render, vps[:1], passes)
        all22, preds = timed(render, vps, passes)
        true = torch.stack([torch.from_numpy(s[0][targets]).float() / 255 for s in states])
        rows.append((name, one, all22, psnr(torch.stack(preds), true), _peak_mib(device)))
    (_, o1, o22, opsnr, _), (_, n1, n22, npsnr, _) = rows[0], rows[-1]
    print(f"\nNeRF synthesis on {device}, {size}x{size}, from the real view alone, {len(states)} held-out states; "
          f"ours: median of {args.repeats} timed passes, naive: one")
    print(f"{'renderer':<16} {'ms (1 view)':>12} {'ms/view (22 batched)':>21} {'s (22 views)':>13} {'PSNR':>7} "
          f"{'peak CUDA MiB' if device.type == 'cuda' else 'peak RSS MiB':>13}")
    for name, one, all22, p, mem in rows:
        per_view = all22 / len(vps)
        print(f"{name:<16} {one:>12.1f} {per_view:>21.1f} {all22 / 1000:>13.2f} {p:>7.2f} {mem:>13.0f}")
    _, _, t22, tpsnr, _ = rows[-2]
    print(f"\nspeed-up of the renderer (both fp32): {n1 / o1:.1f}x (1 view), {n22 / o22:.1f}x (22 views) "
          f"(goal >= 5x); PSNR {opsnr - npsnr:+.2f} dB (goal >= 0)")
    print(f"{samples} workspace samples per ray (the default) against the {trained} it trained with: "
          f"{o22 / t22:.2f}x the time for 22 views, PSNR {opsnr - tpsnr:+.2f} dB")
    if synth_auto.precision == "bf16":
        _, _, b22, bpsnr, _ = rows[1]
        print(f"bf16 autocast (precision=auto on this CPU): {o22 / b22:.2f}x the fp32 speed, PSNR "
              f"{bpsnr - opsnr:+.3f} dB; 22 views in {b22 / 1000:.2f} s (goal <= 1 s), {o22 / 1000:.2f} s in fp32")
    else:
        print(f"precision=auto runs fp32 here (no bf16 units: bf16 would be emulated, and slower); 22 views in "
              f"{o22 / 1000:.2f} s (goal <= 1 s)")
