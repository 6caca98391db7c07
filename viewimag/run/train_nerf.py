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

import argparse
import copy
import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from viewimag.config import check_unchanged
from viewimag.device import autocast, resolve_device, resolve_precision
from viewimag.envs.cameras import rays_through
from viewimag.envs.dataset import MultiViewDataset
from viewimag.envs.tasks import ROOM, task_spec
from viewimag.errors import UserError
from viewimag.run.figures import heldout_curve
from viewimag.run.logger import RunLogger, read_metrics, record_start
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
    # that enter the box; nothing static stands there). Without it the room grid learns a translucent copy
    # of each viewpoint's mean image there; with it, a full run scored lower (docs/view-synthesis-experiments.md),
    # so it is off by default.
    pre_box_opacity: float = 0.0
    # Decay per iteration of the weights' moving average (0: none; 0.998 averages the last ~500 iterations,
    # less early in a run); what it gains: docs/view-synthesis-experiments.md.
    ema: float = 0.998
    # Decoupled (AdamW) weight decay of the networks, not the room grid (0: plain Adam).
    weight_decay: float = 0.0
    # Weight of an L1 loss (per metre) between each ray's expected distance and the true one, on the target rays
    # of the viewpoints whose depth the dataset records (viewimag collect --depth front); 0: off.
    depth_weight: float = 0.0
    # bf16 autocast of the networks, compositing in fp32 (faster with AMX or a GPU; slower where the CPU emulates
    # bf16); auto: bf16 where the device has bf16 units, else fp32.
    precision: str = "auto"
    device: str = "auto"  # auto (CUDA when present), cpu, cuda, cuda:1 ...
    seed: int = 0
    log_every: int = 50
    image_every: int = 500
    checkpoint_every: int = 250
    eval_every: int = 1000  # held-out gain every so many iterations (0: never; needs --eval-data)
    eval_states: int = 12  # held-out steps it is measured on, spread evenly over the eval dataset
    model: NerfConfig = field(default_factory=NerfConfig)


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


RESUMABLE_CHANGES = ("device", "precision")  # may differ when a run resumes


def _validate(cfg: NerfTrainConfig) -> None:
    if not 0.0 <= cfg.ema < 1.0:
        raise UserError(f"ema={cfg.ema}: the moving average's decay must lie in [0, 1)")
    if cfg.weight_decay < 0 or cfg.depth_weight < 0 or cfg.eval_every < 0 or cfg.eval_states < 1:
        raise UserError(f"weight_decay={cfg.weight_decay}, depth_weight={cfg.depth_weight}, "
                        f"eval_every={cfg.eval_every}, eval_states={cfg.eval_states}: weight_decay, depth_weight and "
                        "eval_every must be at least 0 and eval_states at least 1")


class NerfRun:
    """Everything a NeRF training run holds on disk and restores on resume: its data, the model, the
    optimizer, the batch generator and the weights' moving average."""

    def __init__(self, data_path: str, out: str, cfg: NerfTrainConfig, resume: bool, eval_data: str | None, log):
        self.device = resolve_device(cfg.device)  # both settings are checked before any work
        cfg.precision = resolve_precision(cfg.precision, self.device)  # config.json records what ran
        _validate(cfg)
        self.cfg, self.log, self.dir = cfg, log, Path(out)
        self.ckpt_path, self.final_path = self.dir / "checkpoint.pt", self.dir / "nerf.pt"
        if self.final_path.exists():
            raise UserError(f"{self.dir} holds a finished run ({self.final_path.name}); choose another --out")
        if self.ckpt_path.exists() and not resume:
            raise UserError(f"{self.dir} holds an interrupted run; pass --resume to continue it, or choose another "
                            "--out")
        self.steps, self.meta = self._load_data(data_path)
        self.held = None
        if eval_data:
            with MultiViewDataset(eval_data) as ev:
                if ev.viewpoint_names != self.steps.names:
                    raise UserError(f"{eval_data}: its viewpoints differ from {data_path}'s")
                self.held = StepData(ev)

        torch.manual_seed(cfg.seed)
        self.model = ViewNeRF(cfg.model, self.meta.image_size, self.meta.proprio_dim).to(self.device)
        if cfg.model.proprio:
            self.model.encoder.standardise_proprio(self.steps.proprio)
        grid = [self.model.room, self.model.beyond]
        rest = [p for p in self.model.parameters() if all(p is not g for g in grid)]
        self.opt = torch.optim.Adam([{"params": rest, "scale": 1.0, "weight_decay": cfg.weight_decay},
                                     {"params": grid, "scale": cfg.room_lr_scale, "weight_decay": 0.0}], lr=cfg.lr,
                                    decoupled_weight_decay=True, fused=True)  # fused: one kernel, also on a CPU
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.names, self.weights = zip(*((n, p) for n, p in self.model.named_parameters()), strict=True)
        self.average = [w.detach().clone() for w in self.weights] if cfg.ema else None
        self.dir.mkdir(parents=True, exist_ok=True)
        resumed = self.ckpt_path.exists()
        self.start = self._restore() if resumed else 0
        (self.dir / "config.json").write_text(json.dumps({"data": str(data_path), **dataclasses.asdict(cfg)},
                                                         indent=2))
        self.logger = RunLogger(self.dir, self.start if resumed else None, key="iteration")
        record_start(self.dir, iteration=self.start, device=str(self.device), precision=cfg.precision)
        names = self.steps.names
        self.real = names.index(cfg.real_view) if cfg.real_view in names else 0
        self.show = [i for i in range(len(names)) if i != self.real][:: max(1, (len(names) - 1) // 4)][:4]
        self.tracking = self.held is not None and cfg.eval_every > 0  # the held-out curve
        if self.tracking:  # the probe holds the average when scored (no RNG drawn)
            self.probe = self.model if self.average is None else copy.deepcopy(self.model)
            self.saved_mean = torch.from_numpy(self.meta.mean_images)
            self.probe_states = torch.linspace(0, len(self.held.images) - 1,
                                               min(cfg.eval_states, len(self.held.images))).round().long()

    def _load_data(self, data_path: str) -> tuple[StepData, NerfCheckpoint]:
        cfg = self.cfg
        with MultiViewDataset(data_path) as data:
            spec = task_spec(data.task)
            cfg.model.workspace, cfg.model.room = spec.workspace, ROOM
            if cfg.depth_weight and not data.depth_views:
                raise UserError(f"{data_path}: depth_weight={cfg.depth_weight} needs depth images, and this dataset "
                                "has none; collect one with viewimag collect --depth front, or set depth_weight=0")
            steps = StepData(data, depth=bool(cfg.depth_weight))
            first = data.episode(0)
            meta = NerfCheckpoint(cfg.model, data.image_size[0], data.task, data.viewpoints, first.c2w,
                                  first.intrinsics, (steps.mean + 0.5).byte().numpy(),
                                  extra={"data": str(data_path), "iterations": cfg.iterations},
                                  proprio_dim=steps.proprio.shape[1] if cfg.model.proprio else 0)
        return steps, meta

    def _restore(self) -> int:
        # to the CPU: the RNG states must stay there (set_rng_state refuses a CUDA tensor); the weights
        # and the optimizer's state move to the model's device as they load
        blob = torch.load(self.ckpt_path, map_location="cpu", weights_only=False)
        check_unchanged(blob["train_config"], self.cfg, RESUMABLE_CHANGES, str(self.dir))
        self.model.load_state_dict(blob["model"])
        self.opt.load_state_dict(blob["optimizer"])
        self.gen.set_state(blob["generator"])
        torch.set_rng_state(blob["torch_rng"])
        if self.average is not None and blob.get("average") is not None:
            torch._foreach_copy_(self.average, [blob["average"][n] for n in self.names])
        elif self.average is not None:  # a checkpoint from before the average existed
            self.log(f"train-nerf: {self.ckpt_path.name} has no moving average; it starts from the weights at resume")
        self.log(f"train-nerf: resuming at iteration {blob['iteration']}")
        return blob["iteration"]

    def averaged(self) -> dict | None:
        """The weights' average, with the buffers (proprio standardisation) as they are."""
        return None if self.average is None else {**self.model.state_dict(),
                                                  **dict(zip(self.names, self.average, strict=True))}

    def train_step(self, it: int) -> tuple[float, float, float]:
        """One iteration: the photometric (and depth) loss of a batch; (mse, pre-box opacity, depth L1)."""
        cfg, model, device = self.cfg, self.model, self.device
        frac = it / max(1, cfg.iterations - 1)
        lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))
        for group in self.opt.param_groups:
            group["lr"] = lr * group["scale"]
        *batch, dist = _sample(self.steps, cfg, self.gen)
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
        pre = room.pre_box_opacity()
        loss = mse + cfg.depth_weight * depth_l1  # depth_weight is 0 without depth
        self.opt.zero_grad(set_to_none=True)
        (loss + cfg.pre_box_opacity * pre if cfg.pre_box_opacity else loss).backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0, foreach=True)
        self.opt.step()
        if self.average is not None:
            update_average(self.average, self.weights, min(cfg.ema, (1 + it) / (10 + it)))  # short runs: recent
        mse_v, pre_v, depth_v = torch.stack([mse.detach(), pre.detach().float(), depth_l1.detach()]).tolist()
        return mse_v, pre_v, depth_v  # one device sync

    def log_training(self, done: int, mse: float, pre: float, depth: float, rate: float) -> None:
        """The training losses averaged since the last row."""
        cfg = self.cfg
        row = {"loss": mse, "psnr": -10 * math.log10(max(mse, 1e-10)), "pre_box_opacity": pre,
               "lr": self.opt.param_groups[0]["lr"], "it_per_s": rate}
        if cfg.depth_weight:
            row["depth_l1"] = depth  # metres, on the rays with a recorded depth
        self.logger.scalars(done, row, group="train")
        self.log(f"  iteration {done}/{cfg.iterations}: loss {mse:.5f} (PSNR {row['psnr']:.2f} dB), "
                 f"pre-box opacity {pre:.3f}, " + (f"depth error {depth:.3f} m, " if cfg.depth_weight else "")
                 + f"{rate:.2f} it/s, ETA {(cfg.iterations - done) / rate / 60:.1f} min")

    def log_images(self, done: int) -> None:
        source = self.held if self.held is not None else self.steps
        self.logger.image(done, "views/true_vs_imagined",
                          _image_grid(self.model, source, len(source.images) // 2, self.real, self.show))

    def evaluate(self, done: int) -> None:
        """The held-out scores of the averaged weights."""
        if self.average is not None:
            self.probe.load_state_dict(self.averaged())
        with autocast(self.device, self.cfg.precision):
            scores = heldout_scores(self.probe, self.held, self.saved_mean, self.real, self.probe_states)
        self.logger.scalars(done, scores, group="heldout")
        self.log(f"  held-out ({len(self.probe_states)} steps): moving-pixel gain over the mean image "
                 f"{scores['heldout_gain_mean']:+.2f} dB (weakest viewpoint {scores['heldout_gain_min']:+.2f}), "
                 f"PSNR {scores['heldout_psnr']:.2f} dB")

    def checkpoint(self, it: int) -> None:
        _save(self.ckpt_path, {"model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                               "generator": self.gen.get_state(), "torch_rng": torch.get_rng_state(),
                               "iteration": it, "train_config": dataclasses.asdict(self.cfg),
                               "meta": self.meta.to_dict(), "average": self.averaged()})

    def finish(self) -> Path:
        """The final checkpoint, ``nerf.pt`` (the average) and ``nerf_last.pt`` (the last weights), the held-out
        curve; the saved model is loaded back."""
        self.checkpoint(self.cfg.iterations)
        if self.average is not None:
            _save(self.dir / "nerf_last.pt", {"model": self.model.state_dict(), "meta": self.meta.to_dict()})
        _save(self.final_path, {"model": self.averaged() or self.model.state_dict(), "meta": self.meta.to_dict()})
        self.logger.close()
        if self.tracking:
            curve = {self.dir.name: read_metrics(self.dir / "metrics.jsonl")}
            self.log(f"train-nerf: wrote {heldout_curve(curve, self.dir / 'heldout.png')}")
        load_model(self.final_path)
        self.log(f"train-nerf: wrote {self.final_path}")
        return self.final_path


def train_nerf(data_path: str, out: str, cfg: NerfTrainConfig, resume: bool = False, eval_data: str | None = None,
               log=print) -> Path:
    """Train (or, with ``resume``, go on training) a NeRF on a dataset into the run directory ``out``."""
    run = NerfRun(data_path, out, cfg, resume, eval_data, log)
    t0, sums, n = time.perf_counter(), np.zeros(3), 0
    for it in range(run.start, cfg.iterations):
        sums, n, done = sums + run.train_step(it), n + 1, it + 1
        if done % cfg.log_every == 0 or done == cfg.iterations:
            run.log_training(done, *(sums / n), rate=(done - run.start) / (time.perf_counter() - t0))
            sums, n = np.zeros(3), 0
        if done % cfg.image_every == 0 or done == cfg.iterations:
            run.log_images(done)
        if run.tracking and (done % cfg.eval_every == 0 or done == cfg.iterations):
            run.evaluate(done)
        if done % cfg.checkpoint_every == 0:
            run.checkpoint(done)
    return run.finish()


# The command line: ``viewimag train-nerf``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="multi-view .h5 dataset (viewimag collect)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--preset", default="cpu",
                   help="cpu (with proprioception; 1 h on two AMX-BF16 cores, 1.8-3 h without) or paper-gpu")
    p.add_argument("--eval-data", help="held-out dataset for the TensorBoard pictures")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="e.g. iterations=2000 model.hidden=32")


def main(args: argparse.Namespace) -> None:
    from viewimag.config import apply_overrides
    from viewimag.run.presets import nerf_preset

    cfg = apply_overrides(nerf_preset(args.preset), args.overrides)
    train_nerf(args.data, args.out, cfg, resume=args.resume, eval_data=args.eval_data,
               log=functools.partial(print, flush=True))
