"""Train the view synthesizer (a latent-conditioned NeRF) on a multi-view dataset.

Each sample is one time step: a random number of its views (1..max_input_views; the real view
alone with probability ``real_only``, as at run time) goes through the encoder, and rays of other
views of the same step are rendered and compared with the true pixels (photometric loss). Three
quarters of the rays (``moving_rays``) are drawn where the image differs from that viewpoint's
mean image: the arm and the door, which a blurry mean scene would get wrong. The room's opacity
between the camera and the workspace box, where nothing static stands, is logged, and can be
penalised (``pre_box_opacity``, off by default). An exponential moving average of the weights
(``ema``, on by default) is kept beside them: ``nerf.pt`` holds the average, ``nerf_last.pt`` the
last weights. With ``--eval-data``, the moving-pixel gain over the mean image on a few held-out
steps (from the real view alone, every other viewpoint) is logged every ``eval_every`` iterations:
the curve shows whether held-out quality still rises or the model has begun to memorise.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from viewimag.analysis.curves import heldout_curve
from viewimag.config import config_changes, flat
from viewimag.device import autocast, resolve_device, resolve_precision
from viewimag.envs.cameras import rays_through
from viewimag.envs.dataset import MultiViewDataset
from viewimag.envs.tasks import ROOM, task_spec
from viewimag.errors import UserError
from viewimag.run.logger import keep_metrics_upto, read_metrics
from viewimag.synthesis.metrics import moving_gain, moving_mask, psnr
from viewimag.synthesis.nerf import NerfCheckpoint, NerfConfig, ViewNeRF, full_image_rays, load_model, to_uint8


@dataclass
class NerfTrainConfig:
    iterations: int = 11000
    batch_states: int = 8
    target_views: int = 4
    rays_per_view: int = 96
    max_input_views: int = 3
    real_view: str = "front"  # the view the agent gets at run time
    real_only: float = 0.75  # probability that the real view alone is the input
    moving_rays: float = 0.75  # fraction of rays drawn on moving pixels
    lr: float = 2e-3
    lr_final: float = 2e-4
    room_lr_scale: float = 50.0  # the room grid's learning rate relative to lr (grids learn fast)
    # Weight of a penalty on the room's opacity between the camera and the workspace box (mean over rays
    # that enter the box; nothing static stands there). Without it the room grid learns a translucent
    # copy of each viewpoint's mean image there (21-49% opacity on the Door views). 0.1 removed it and
    # gained +0.12 dB at iteration 2,000, but with 8,000 iterations gave +3.05 dB against +3.29 for the
    # 11,000-iteration preset without it (results/nerf-door-cpu-prebox/), so it is off by default.
    pre_box_opacity: float = 0.0
    # Decay per iteration of the weights' moving average (0: none; 0.998 averages the last ~500 iterations,
    # less early in a run). Seed 1 of this preset: +0.04 dB moving-pixel gain over its last weights (−0.03 to +0.15
    # per viewpoint, 18 of 22 up; results/nerf-door-cpu-seed1/).
    ema: float = 0.998
    # Decoupled (AdamW) weight decay of the networks, not the room grid (0: plain Adam).
    weight_decay: float = 0.0
    # Weight of an L1 loss (per metre) between each ray's expected distance and the true one, on the target rays
    # of the viewpoints whose depth the dataset records (viewimag collect --depth front); 0: off.
    depth_weight: float = 0.0
    # bf16 autocast of the networks, compositing in fp32 (1.4x faster with AMX; emulated, without bf16 units, 1.4x
    # slower than fp32); auto: bf16 where the device has bf16 units, else fp32.
    precision: str = "auto"
    device: str = "auto"  # auto (CUDA when present), cpu, cuda, cuda:1 ...
    seed: int = 0
    log_every: int = 50
    image_every: int = 500
    checkpoint_every: int = 250
    eval_every: int = 1000  # held-out gain every so many iterations (0: never; needs --eval-data)
    eval_states: int = 12  # held-out steps it is measured on, spread evenly over the eval dataset
    model: NerfConfig = field(default_factory=NerfConfig)


PRESETS = {
    # The paper's encoder plus the step's proprioception (model.proprio; model.proprio=false gives the paper's
    # encoder alone): on held-out Door, from the front view, it is the only configuration measured to clear the
    # +3 dB moving-pixel goal on all 22 viewpoints (three seeds, results/nerf-door80e5-11k-proprio*/); the
    # paper's encoder reached +2.22 dB on its weakest viewpoint at best. Time: 57-59 min at 3.1-3.2 it/s on a
    # 2-core CPU with AMX (measured without proprio, which costs an iteration nothing); in fp32 without bf16 units,
    # 96-106 min at 1.6-1.9 it/s on a 2-core AMD EPYC, about 3 h at 1.0 it/s on a 2-core Xeon (without proprio).
    "cpu": NerfTrainConfig(model=NerfConfig(proprio=True)),
    # The paper-size model for a GPU, with the paper's encoder (not yet run): finer tri-planes, a wider MLP, more
    # samples and rays.
    "paper-gpu": NerfTrainConfig(
        iterations=100_000, batch_states=32, target_views=8, rays_per_view=256, lr=5e-4, lr_final=5e-5,
        model=NerfConfig(latent_dim=512, plane_res=64, plane_channels=32, hidden=256, workspace_samples=64,
                         room_samples=48, room_res=(192, 224, 112)),
    ),
}


DESCRIPTIONS = {"cpu": "the paper's encoder + the step's proprioception, CPU size (about 1 h on 2 AMX cores)",
                "paper-gpu": "the paper's encoder at the paper's size, for a GPU"}


def preset(name: str) -> NerfTrainConfig:
    if name not in PRESETS:
        raise UserError(f"unknown preset '{name}'; valid: {', '.join(PRESETS)} (viewimag presets describes each)")
    return dataclasses.replace(PRESETS[name], model=dataclasses.replace(PRESETS[name].model))


class StepData:
    """All time steps of a dataset in memory: images (N, V, H, W, 3) uint8, cameras per view, the
    proprioception (N, P), and the recorded depth images (N, D, H, W) of the dataset's depth viewpoints
    (``depth_slot``: each viewpoint's index among them, −1 for none) when ``depth``."""

    def __init__(self, data: MultiViewDataset, depth: bool = False):
        images, c2w, K, proprio, depths = [], [], [], [], []
        total = 0.0
        for i in range(len(data)):
            g = data.group(i)
            images.append(g["images"][()])
            total = total + images[-1].sum(0, dtype=np.float64)  # the mean without a float copy of every image
            c2w.append(np.broadcast_to(g["c2w"][()], (len(images[-1]), *g["c2w"].shape)))
            K.append(np.broadcast_to(g["intrinsics"][()], (len(images[-1]), *g["intrinsics"].shape)))
            proprio.append(g["proprio"][()])
            if depth:
                depths.append(g["depth"][()])
        self.images = torch.from_numpy(np.concatenate(images))
        self.c2w = torch.from_numpy(np.concatenate(c2w)).float()
        self.K = torch.from_numpy(np.concatenate(K)).float()
        self.proprio = torch.from_numpy(np.concatenate(proprio)).float()
        self.names = data.viewpoint_names
        self.mean = torch.from_numpy(total / len(self.images)).float()  # (V, H, W, 3) per-viewpoint mean image
        self.depth = torch.from_numpy(np.concatenate(depths)) if depth else None
        self.depth_slot = torch.full((len(self.names),), -1, dtype=torch.long)
        self.depth_slot[data.depth_views] = torch.arange(len(data.depth_views))


def _sample(data: StepData, cfg: NerfTrainConfig, gen: torch.Generator):
    """One training batch: input views (with a mask), target rays, their true colours, the steps' proprioception
    and, with ``data.depth``, their true distances (NaN on viewpoints without depth)."""
    N, V, H, W, _ = data.images.shape
    B, P = cfg.batch_states, cfg.rays_per_view
    M, T = min(cfg.max_input_views, V), min(cfg.target_views, V)
    steps = torch.randint(N, (B,), generator=gen)
    views = torch.argsort(torch.rand(B, V, generator=gen), -1)
    inputs = views[:, :M].clone()
    count = torch.randint(1, M + 1, (B,), generator=gen)
    if cfg.real_view in data.names:
        real = data.names.index(cfg.real_view)
        alone = torch.rand(B, generator=gen) < cfg.real_only
        inputs[alone, 0], count[alone] = real, 1
    mask = torch.arange(M)[None] < count[:, None]
    targets = views[:, -T:]
    true = data.images[steps[:, None], targets].float() / 255.0  # (B, T, H, W, 3)
    moving = moving_mask(true, data.mean[targets] / 255.0).view(B * T, -1)
    k_moving = int(P * cfg.moving_rays)
    uniform = torch.randint(H * W, (B, T, P - k_moving), generator=gen)
    on_moving = torch.multinomial(moving.float() + 1e-3, k_moving, True, generator=gen)
    pix = torch.cat([uniform, on_moving.view(B, T, -1)], -1)
    u, v = (pix % W).float() + 0.5, (pix // W).float() + 0.5
    c2w = data.c2w[steps[:, None], targets]
    o, d = rays_through(c2w, data.K[steps[:, None], targets], u, v)
    rgb = true.view(B, T, -1, 3).gather(2, pix[..., None].expand(-1, -1, -1, 3))
    dist = None
    if data.depth is not None:
        slot = data.depth_slot[targets]
        z = data.depth[steps[:, None], slot.clamp(min=0)].view(B, T, -1).gather(2, pix).float()  # along the axis
        cos = (d * -c2w[:, :, None, :3, 2]).sum(-1)  # the camera looks along −z
        dist = torch.where(slot[..., None] >= 0, z / cos, torch.nan).reshape(B, -1)
    return (data.images[steps[:, None], inputs], data.c2w[steps[:, None], inputs], data.K[steps[:, None], inputs],
            mask, o.reshape(B, -1, 3), d.reshape(B, -1, 3), rgb.reshape(B, -1, 3), data.proprio[steps], dist)


@torch.no_grad()
def update_average(average: list[torch.Tensor], weights: Sequence[torch.Tensor], decay: float) -> None:
    """average ← decay · average + (1 − decay) · weights, in place, for each pair of tensors."""
    torch._foreach_lerp_(average, weights, 1.0 - decay)


def _save(path: Path, blob: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)


def _image_grid(model: ViewNeRF, data: StepData, step: int, real: int, views: list[int]) -> np.ndarray:
    """Rows: true views, then views imagined from the real view alone. (H·2, W·len(views), 3) uint8."""
    H, W = data.images.shape[2:4]
    dev = next(model.parameters()).device
    with torch.no_grad():
        latent = model.encode(data.images[step, None, None, real].to(dev), data.c2w[step, None, None, real].to(dev),
                              data.K[step, None, None, real].to(dev), None, data.proprio[step, None].to(dev))
        o, d = full_image_rays(data.c2w[step, views].to(dev), data.K[step, views].to(dev), H, W)
        pred = model.render(latent, o.reshape(1, -1, 3), d.reshape(1, -1, 3))
    pred = (pred.view(len(views), H, W, 3).clamp(0, 1) * 255).byte().cpu()
    true = data.images[step, views]
    return torch.cat([torch.cat(list(true), 1), torch.cat(list(pred), 1)], 0).numpy()


@torch.no_grad()
def heldout_scores(model: ViewNeRF, data: StepData, mean: torch.Tensor, real: int, states: torch.Tensor) -> dict:
    """The moving-pixel gain over the mean image (uint8 (V, H, W, 3), as saved with the model; mean and weakest
    over viewpoints, dB) and the overall PSNR of every viewpoint but ``real``, imagined from the real view alone
    at ``states``, as eval-nerf scores them."""
    H, W = data.images.shape[2:4]
    dev = next(model.parameters()).device
    targets = [i for i in range(data.images.shape[1]) if i != real]
    o, d = full_image_rays(data.c2w[0, targets].to(dev), data.K[0, targets].to(dev), H, W)
    o, d = o.reshape(1, -1, 3), d.reshape(1, -1, 3)
    latent = model.encode(*(t[states, real:real + 1].to(dev) for t in (data.images, data.c2w, data.K)), None,
                          data.proprio[states].to(dev))
    pred = model.render_views(latent, o, d, model.room_segments(o, d)).view(len(states), len(targets), H, W, 3)
    pred = to_uint8(pred).cpu().float() / 255  # scored as the uint8 images eval-nerf sees
    true = data.images[states][:, targets].float() / 255
    gains = [moving_gain(pred[:, j], true[:, j], mean[i].float() / 255) for j, i in enumerate(targets)]
    gains = [g for g in gains if g is not None] or [math.nan]  # nan: nothing moved in these steps
    return {"heldout_gain_mean": float(np.mean(gains)), "heldout_gain_min": min(gains),
            "heldout_psnr": psnr(pred, true)}


def train_nerf(data_path: str, out: str, cfg: NerfTrainConfig, resume: bool = False, eval_data: str | None = None,
               log=print) -> Path:
    device = resolve_device(cfg.device)  # both settings are checked before any work
    cfg.precision = resolve_precision(cfg.precision, device)  # config.json records what ran
    if not 0.0 <= cfg.ema < 1.0:
        raise UserError(f"ema={cfg.ema}: the moving average's decay must lie in [0, 1)")
    if cfg.weight_decay < 0 or cfg.depth_weight < 0 or cfg.eval_every < 0 or cfg.eval_states < 1:
        raise UserError(f"weight_decay={cfg.weight_decay}, depth_weight={cfg.depth_weight}, "
                        f"eval_every={cfg.eval_every}, eval_states={cfg.eval_states}: weight_decay, depth_weight and "
                        "eval_every must be at least 0 and eval_states at least 1")
    out_dir = Path(out)
    ckpt_path, final_path = out_dir / "checkpoint.pt", out_dir / "nerf.pt"
    if final_path.exists():
        raise UserError(f"{out_dir} holds a finished run ({final_path.name}); choose another --out")
    if ckpt_path.exists() and not resume:
        raise UserError(f"{out_dir} holds an interrupted run; pass --resume to continue it, or choose another --out")
    with MultiViewDataset(data_path) as data:
        spec = task_spec(data.task)
        cfg.model.workspace, cfg.model.room = spec.workspace, ROOM
        if cfg.depth_weight and not data.depth_views:
            raise UserError(f"{data_path}: depth_weight={cfg.depth_weight} needs depth images, and this dataset has "
                            "none; collect one with viewimag collect --depth front, or set depth_weight=0")
        steps = StepData(data, depth=bool(cfg.depth_weight))
        first = data.episode(0)
        meta = NerfCheckpoint(cfg.model, data.image_size[0], data.task, data.viewpoints, first.c2w, first.intrinsics,
                              (steps.mean + 0.5).byte().numpy(), extra={"data": str(data_path)},
                              proprio_dim=steps.proprio.shape[1] if cfg.model.proprio else 0)
    held = None
    if eval_data:
        with MultiViewDataset(eval_data) as ev:
            if ev.viewpoint_names != steps.names:
                raise UserError(f"{eval_data}: its viewpoints differ from {data_path}'s")
            held = StepData(ev)

    torch.manual_seed(cfg.seed)
    model = ViewNeRF(cfg.model, meta.image_size, meta.proprio_dim).to(device)
    if cfg.model.proprio:
        model.encoder.standardise_proprio(steps.proprio)
    grid = [model.room, model.beyond]
    rest = [p for p in model.parameters() if all(p is not g for g in grid)]
    opt = torch.optim.Adam([{"params": rest, "scale": 1.0, "weight_decay": cfg.weight_decay},
                            {"params": grid, "scale": cfg.room_lr_scale, "weight_decay": 0.0}], lr=cfg.lr,
                           decoupled_weight_decay=True, fused=True)  # fused: one kernel for all tensors, also on a CPU
    gen = torch.Generator().manual_seed(cfg.seed)
    names, weights = zip(*((n, p) for n, p in model.named_parameters()), strict=True)
    average = [w.detach().clone() for w in weights] if cfg.ema else None
    start = 0
    out_dir.mkdir(parents=True, exist_ok=True)
    if ckpt_path.exists():
        # to the CPU: the RNG states must stay there (set_rng_state refuses a CUDA tensor); the weights
        # and the optimizer's state move to the model's device as they load
        blob = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        diffs = config_changes(flat(blob["train_config"]), flat(cfg), flat(NerfTrainConfig()), ("device", "precision"))
        if diffs:
            raise UserError(f"{ckpt_path}: was trained with another config: {diffs}; resume with its settings")
        model.load_state_dict(blob["model"])
        opt.load_state_dict(blob["optimizer"])
        gen.set_state(blob["generator"])
        torch.set_rng_state(blob["torch_rng"])
        if average is not None and blob.get("average") is not None:
            torch._foreach_copy_(average, [blob["average"][n] for n in names])
        elif average is not None:  # a checkpoint from before the average existed
            log(f"train-nerf: {ckpt_path.name} has no moving average; it starts from the weights at resume")
        start = blob["iteration"]
        log(f"train-nerf: resuming at iteration {start}")
    (out_dir / "config.json").write_text(json.dumps({"data": str(data_path), **dataclasses.asdict(cfg)}, indent=2))

    from torch.utils.tensorboard import SummaryWriter

    # what was logged after the checkpoint goes: events at steps >= purge_step are hidden (all steps are >= 1)
    writer = SummaryWriter(out_dir / "tb", purge_step=start + 1)
    keep_metrics_upto(out_dir / "metrics.jsonl", "iteration", start)
    metrics = (out_dir / "metrics.jsonl").open("a")
    real = steps.names.index(cfg.real_view) if cfg.real_view in steps.names else 0
    show = [i for i in range(len(steps.names)) if i != real][:: max(1, (len(steps.names) - 1) // 4)][:4]
    t0, loss_sum, pre_sum, depth_sum, n = time.perf_counter(), 0.0, 0.0, 0.0, 0

    def averaged() -> dict | None:  # the weights' average, with the buffers (proprio standardisation) as they are
        return None if average is None else {**model.state_dict(), **dict(zip(names, average, strict=True))}

    tracking = held is not None and cfg.eval_every > 0  # the held-out curve
    if tracking:
        probe = model if average is None else copy.deepcopy(model)  # holds the average when scored (no RNG drawn)
        saved_mean = torch.from_numpy(meta.mean_images)
        probe_states = torch.linspace(0, len(held.images) - 1, min(cfg.eval_states, len(held.images))).round().long()

    def checkpoint(it: int) -> None:
        _save(ckpt_path, {"model": model.state_dict(), "optimizer": opt.state_dict(), "generator": gen.get_state(),
                          "torch_rng": torch.get_rng_state(), "iteration": it, "train_config": dataclasses.asdict(cfg),
                          "meta": meta.to_dict(), "average": averaged()})

    for it in range(start, cfg.iterations):
        frac = it / max(1, cfg.iterations - 1)
        lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))
        for group in opt.param_groups:
            group["lr"] = lr * group["scale"]
        *batch, dist = _sample(steps, cfg, gen)
        imgs, c2w, K, mask, o, d, rgb, prop = (t.to(device) for t in batch)
        with autocast(device, cfg.precision):
            room = model.room_segments(o, d, jitter=True)
            latent = model.encode(imgs, c2w, K, mask, prop)
            pred = model.render(latent, o, d, jitter=True, room=room, depth=dist is not None)
        if dist is not None:
            pred, pred_dist = pred
            dist = dist.to(device)
            known = ~dist.isnan()
            depth_l1 = ((pred_dist.float() - dist.nan_to_num()).abs() * known).sum() / known.sum().clamp(min=1)
        else:
            depth_l1 = torch.zeros((), device=device)
        mse = torch.nn.functional.mse_loss(pred.float(), rgb)
        pre = model.pre_box_opacity(room)
        loss = mse + cfg.depth_weight * depth_l1  # depth_weight is 0 without depth
        opt.zero_grad(set_to_none=True)
        (loss + cfg.pre_box_opacity * pre if cfg.pre_box_opacity else loss).backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0, foreach=True)
        opt.step()
        if average is not None:
            update_average(average, weights, min(cfg.ema, (1 + it) / (10 + it)))  # short runs: recent weights
        mse_value, pre_value, depth_value = torch.stack([mse.detach(), pre.detach().float(),
                                                         depth_l1.detach()]).tolist()  # one device sync
        loss_sum, pre_sum, depth_sum, n = loss_sum + mse_value, pre_sum + pre_value, depth_sum + depth_value, n + 1
        done = it + 1
        if done % cfg.log_every == 0 or done == cfg.iterations:
            mean = loss_sum / n
            rate = (done - start) / (time.perf_counter() - t0)
            row = {"iteration": done, "loss": mean, "psnr": -10 * math.log10(max(mean, 1e-10)),
                   "pre_box_opacity": pre_sum / n, "lr": opt.param_groups[0]["lr"], "it_per_s": rate}
            if cfg.depth_weight:
                row["depth_l1"] = depth_sum / n  # metres, on the rays with a recorded depth
            for key in ("loss", "psnr", "pre_box_opacity", "lr", "depth_l1"):
                if key in row:
                    writer.add_scalar(f"train/{key}", row[key], done)
            metrics.write(json.dumps(row) + "\n")
            metrics.flush()
            log(f"  iteration {done}/{cfg.iterations}: loss {mean:.5f} (PSNR {row['psnr']:.2f} dB), "
                f"pre-box opacity {row['pre_box_opacity']:.3f}, "
                + (f"depth error {row['depth_l1']:.3f} m, " if cfg.depth_weight else "") + f"{rate:.2f} it/s, "
                f"ETA {(cfg.iterations - done) / rate / 60:.1f} min")
            loss_sum, pre_sum, depth_sum, n = 0.0, 0.0, 0.0, 0
        if done % cfg.image_every == 0 or done == cfg.iterations:
            source = held if held is not None else steps
            grid = _image_grid(model, source, len(source.images) // 2, real, show)
            writer.add_image("views/true_vs_imagined", grid, done, dataformats="HWC")
        if tracking and (done % cfg.eval_every == 0 or done == cfg.iterations):
            if average is not None:
                probe.load_state_dict(averaged())
            with autocast(device, cfg.precision):
                scores = heldout_scores(probe, held, saved_mean, real, probe_states)
            for key, value in scores.items():
                writer.add_scalar(f"heldout/{key.removeprefix('heldout_')}", value, done)
            metrics.write(json.dumps({"iteration": done, **scores}) + "\n")
            metrics.flush()
            log(f"  held-out ({len(probe_states)} steps): moving-pixel gain over the mean image "
                f"{scores['heldout_gain_mean']:+.2f} dB (weakest viewpoint {scores['heldout_gain_min']:+.2f}), "
                f"PSNR {scores['heldout_psnr']:.2f} dB")
        if done % cfg.checkpoint_every == 0:
            checkpoint(done)
    checkpoint(cfg.iterations)
    if average is not None:
        _save(out_dir / "nerf_last.pt", {"model": model.state_dict(), "meta": meta.to_dict()})
    final = averaged() or model.state_dict()
    _save(final_path, {"model": final, "meta": meta.to_dict()})
    writer.close()
    metrics.close()
    if tracking:
        curve = {out_dir.name: read_metrics(out_dir / "metrics.jsonl")}
        log(f"train-nerf: wrote {heldout_curve(curve, out_dir / 'heldout.png')}")
    load_model(final_path)  # the saved model must load back
    log(f"train-nerf: wrote {final_path}")
    return final_path
