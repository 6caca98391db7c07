"""ViewNeRF: the field (field.py) with its renderers.

``render`` evaluates the volume-rendering integral with stratified samples clipped to the workspace box
(where the MLP runs) plus stratified samples of the cheap room grid, the room's segments computed once
per viewpoint (:class:`RoomSegments`). Decoding z once and reusing it for every ray and every candidate
viewpoint is what makes imagining all N candidates affordable; ``render_views`` also skips the MLP in
the empty cells of an occupancy grid. ``render_naive`` is the textbook renderer of the same network (64
coarse + 128 importance samples along the whole ray, the field evaluated at every one of them) that the
speed benchmark compares against. All three composite with :func:`rendering.composite`, in fp32.
"""

from __future__ import annotations

import torch

from viewimag.synthesis.nerf.field import Latent, NerfField, cell_index, padded_index
from viewimag.synthesis.nerf.rendering import (
    RENDER_CHUNK,
    RENDER_SAMPLES_FACTOR,
    RoomSegments,
    composite,
    ray_box,
    stratified,
)


class ViewNeRF(NerfField):
    def _room(self, o, d, near, far, jitter):
        t = stratified(near, far, self.cfg.room_samples, jitter)
        x = o[..., None, :] + d[..., None, :] * t[..., None]
        B, R = o.shape[:2]
        sigma, rgb = self.room_field(x.reshape(B, -1, 3))
        return composite(t, sigma.view(B, R, -1), rgb.view(B, R, -1, 3), far)

    def room_segments(self, o: torch.Tensor, d: torch.Tensor, jitter: bool = False) -> RoomSegments:
        """The state-independent parts of rays o, d (B, R, 3); reusable for every state."""
        w_near, w_far = ray_box(o, d, self.cfg.workspace)
        r_near, r_far = ray_box(o, d, self.cfg.room)
        hit = w_far > w_near
        pre = self._room(o, d, r_near, torch.where(hit, w_near, r_far), jitter)
        post = self._room(o, d, torch.where(hit, w_far, r_far), r_far, jitter)
        c_post = post.colour + post.transmittance[..., None] * torch.sigmoid(self.beyond)
        return RoomSegments(hit, w_near, torch.where(hit, w_far, w_near), pre.colour, pre.transmittance, c_post,
                            pre.distance, post.distance + post.transmittance * r_far)

    def render(self, latent: Latent, o: torch.Tensor, d: torch.Tensor, jitter: bool = False,
               occupancy: torch.Tensor | None = None, room: RoomSegments | None = None, depth: bool = False,
               samples: int | None = None):
        """Colours (B, R, 3) of rays o, d (B, R, 3) through the scenes that ``latent`` encodes.

        ``room``: this ray batch's :meth:`room_segments`, if cached. ``occupancy``: one step's
        :meth:`occupancy` grid (B = 1): skip the MLP in its empty cells (inference). ``depth``: also
        return the expected distance along each ray (B, R), Σ wᵢtᵢ over all samples (rays that leave
        the room count as ending where they leave it). ``samples``: workspace samples per ray (default: the
        count it trains with, ``cfg.workspace_samples``).
        """
        room = self.room_segments(o, d, jitter) if room is None else room
        B, R = o.shape[:2]
        t = stratified(room.near, room.far, samples or self.cfg.workspace_samples, jitter)
        if occupancy is None:
            x = (o[..., None, :] + d[..., None, :] * t[..., None]).reshape(B, -1, 3)
            sigma, rgb = self.workspace_field(latent, x, d[..., None, :].expand(B, R, t.shape[-1], 3).reshape(B, -1, 3))
        else:
            sigma, rgb = self._occupied_field(latent, occupancy, o, d, t, room.hit)
        box = composite(t, sigma.view(B, R, -1) * room.hit[..., None], rgb.view(B, R, -1, 3), room.far)
        colour = room.c_pre + room.t_pre[..., None] * (box.colour + box.transmittance[..., None] * room.c_post)
        if not depth:
            return colour
        return colour, room.d_pre + room.t_pre * (box.distance + box.transmittance * room.d_post)

    @property
    def inference_samples(self) -> int:
        """Workspace samples per ray when imagining (see ``RENDER_SAMPLES_FACTOR``)."""
        return round(RENDER_SAMPLES_FACTOR * self.cfg.workspace_samples)

    @torch.no_grad()
    def render_views(self, latent: Latent, o: torch.Tensor, d: torch.Tensor, room: RoomSegments,
                     chunk: int = RENDER_CHUNK, samples: int | None = None) -> torch.Tensor:
        """Colours (B, R, 3) of rays o, d (1, R, 3) shared by every step of ``latent`` (inference: empty
        cells skipped, ``samples`` workspace samples per ray, default :attr:`inference_samples`);
        ``room``: the rays' :meth:`room_segments`. One step and ``chunk`` rays per pass, whatever B, so
        that a pass's tensors stay small (larger passes page-fault under glibc malloc:
        docs/view-synthesis-experiments.md)."""
        out = []
        for b in range(latent.planes.shape[0]):
            step = latent.select(b)
            occ = self.occupancy(step)
            for i in range(0, o.shape[1], chunk):
                c = slice(i, i + chunk)
                out.append(self.render(step, o[:, c], d[:, c], occupancy=occ, room=room.rays(c),
                                       samples=samples or self.inference_samples))
        return torch.cat(out, 1).view(latent.planes.shape[0], o.shape[1], 3)

    def _occupied_field(self, latent: Latent, occupancy: torch.Tensor, o, d, t, hit):
        """σ (1, R·S) and rgb (1, R·S, 3) at samples t (1, R, S) of rays o, d (1, R, 3) through one step's
        scene: the MLP runs only on samples in occupied cells of rays that enter the box, zero elsewhere."""
        if o.shape[0] != 1:
            raise ValueError(f"an occupancy grid renders one step at a time, got {o.shape[0]}")
        R, S = t.shape[1:]
        res = occupancy.shape[-1]
        scale = res / (self.workspace_hi - self.workspace_lo)
        cell = torch.addcmul(((o[0] - self.workspace_lo) * scale)[:, None], (d[0] * scale)[:, None], t[0, ..., None])
        keep = occupancy.reshape(-1)[cell_index(cell, res)] & hit[0, :, None]
        idx = keep.view(-1).nonzero()[:, 0]
        sigma, rgb = o.new_zeros(R * S), o.new_zeros(R * S, 3)
        if len(idx):
            p = padded_index(idx)
            ray = p // S
            dirs = d[0, ray]
            s, c = self.workspace_field(latent, (o[0, ray] + dirs * t.reshape(-1)[p, None])[None], dirs[None])
            sigma[idx], rgb[idx] = s[0, :len(idx)], c[0, :len(idx)]
        return sigma[None], rgb[None]

    def _full_field(self, latent: Latent, x, d):
        B, R, S = x.shape[:3]
        s_w, c_w = self.workspace_field(latent, x.reshape(B, -1, 3), d[..., None, :].expand_as(x).reshape(B, -1, 3))
        s_r, c_r = self.room_field(x.reshape(B, -1, 3))
        x = x.reshape(B, -1, 3)
        inside = ((x >= self.workspace_lo) & (x <= self.workspace_hi)).all(-1)  # the fields never overlap
        sigma = torch.where(inside, s_w, s_r)
        rgb = torch.where(inside[..., None], c_w, c_r)
        return sigma.view(B, R, S), rgb.view(B, R, S, 3)

    def render_naive(self, latent: Latent, o, d, coarse: int = 64, fine: int = 128) -> torch.Tensor:
        """The textbook renderer of the same field: 64 stratified + 128 importance samples along the
        whole ray, the network evaluated at every sample."""
        near, far = ray_box(o, d, self.cfg.room)
        t_c = stratified(near, far, coarse, jitter=False)
        sigma, rgb = self._full_field(latent, o[..., None, :] + d[..., None, :] * t_c[..., None], d)
        # Inverse-CDF sampling of the coarse weights.
        pdf = composite(t_c, sigma, rgb, far).weights + 1e-5
        cdf = torch.cat([torch.zeros_like(pdf[..., :1]), torch.cumsum(pdf / pdf.sum(-1, keepdim=True), -1)], -1)
        edges = torch.cat([t_c, far[..., None]], -1)
        u = ((torch.arange(fine, dtype=o.dtype, device=o.device) + 0.5) / fine).expand(*cdf.shape[:-1], fine)
        idx = torch.searchsorted(cdf.contiguous(), u.contiguous(), right=True).clamp(1, cdf.shape[-1] - 1)
        c0, c1 = cdf.gather(-1, idx - 1), cdf.gather(-1, idx)
        b0, b1 = edges.gather(-1, idx - 1), edges.gather(-1, idx)
        t_f = b0 + (u - c0) / (c1 - c0).clamp(min=1e-6) * (b1 - b0)
        t = torch.cat([t_c, t_f], -1).sort(-1).values
        x = o[..., None, :] + d[..., None, :] * t[..., None]
        sigma, rgb = self._full_field(latent, x, d)
        fine_pass = composite(t, sigma, rgb, far)
        return fine_pass.colour + fine_pass.transmittance[..., None] * torch.sigmoid(self.beyond)

