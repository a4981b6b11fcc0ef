"""Planning metrics (docs/evaluation.md): L2 at t / mean up to t, and the ego-box collision rate.

Conventions (all positions in the last history frame's ego frame, contract 4):

- ``l2_at[t]``: mean over windows of ||pred_t - gt_t|| at future step t (UniAD / OccWorld).
- ``l2_mean_upto[t]``: mean over steps 0..t of ``l2_at`` (ST-P3). With every step valid this is
  the ST-P3 number (mean over windows of the mean over the first t+1 steps).
- Collision: the ego box (4.084 m x 1.85 m, ST-P3's nuScenes ego size) centred at the trajectory
  point, heading = direction of travel from the previous point (the origin for step 0; a step
  with no motion keeps the previous heading, 0 at the start), is rasterized in a BEV grid of
  0.5 m cells over +-50 m; the GT agent boxes of that future frame are rasterized in the same grid;
  a collision is any shared cell. A cell belongs to a box when its centre lies inside the box; the
  cell holding an agent's centre always belongs to it, so small agents (cones, pedestrians)
  never vanish between cell centres. ``collision_point`` is the centre-point variant: the cell of
  the trajectory point is occupied by an agent. Steps where the GT trajectory itself collides
  (under the same variant) are excluded, as ST-P3 does, so the oracle scores 0 by construction.
- ``collision_*_at[t]``: rate at step t; ``collision_*_mean_upto[t]``: collisions over steps
  0..t divided by eligible steps 0..t.

Everything accumulates as sums / counts (float64 L2 sums, int64 counts) and is all-reduced.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from occtens.distributed import all_reduce_sum
from occtens.eval.batch import pose_kind, predictor_view
from occtens.eval.bootstrap import DEFAULT_RESAMPLES, bootstrap_ci
from occtens.eval.loop import all_scene_names, count_all, iterate_batches, report_header, scene_groups
from occtens.eval.metrics import CountAccumulator

__all__ = [
    "EGO_LENGTH",
    "EGO_WIDTH",
    "BEVSpec",
    "headings_from_traj",
    "points_in_boxes",
    "rasterize_boxes_bev",
    "box_collisions",
    "PlanningAccumulator",
]

EGO_LENGTH = 4.084
EGO_WIDTH = 1.85


@dataclass(frozen=True)
class BEVSpec:
    """The collision raster: square, centred on the ego of the last history frame."""

    resolution: float = 0.5
    half_extent: float = 50.0

    @property
    def size(self) -> int:
        return int(round(2 * self.half_extent / self.resolution))

    def validate(self) -> "BEVSpec":
        if self.resolution <= 0:
            raise ValueError(f"BEVSpec.resolution must be > 0, got {self.resolution}")
        if self.half_extent <= 0:
            raise ValueError(f"BEVSpec.half_extent must be > 0, got {self.half_extent}")
        return self

    def cell_of(self, xy: torch.Tensor) -> torch.Tensor:
        """(..., 2) metres -> (..., 2) int64 cell indices (may be outside [0, size))."""
        return torch.floor((xy.to(torch.float64) + self.half_extent) / self.resolution).to(torch.int64)

    def center_of(self, ij: torch.Tensor) -> torch.Tensor:
        """(..., 2) int64 cells -> (..., 2) float64 metres."""
        return -self.half_extent + (ij.to(torch.float64) + 0.5) * self.resolution


def headings_from_traj(traj_BF2: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """(B, F, 2) -> (B, F) float64 heading of travel into each point (previous heading if static)."""
    traj = traj_BF2.to(torch.float64)
    prev = torch.cat([torch.zeros_like(traj[:, :1]), traj[:, :-1]], dim=1)
    d = traj - prev
    moving = d.norm(dim=-1) > eps
    raw = torch.atan2(d[..., 1], d[..., 0])
    out = torch.zeros_like(raw)
    last = torch.zeros_like(raw[:, 0])
    for f in range(traj.shape[1]):
        last = torch.where(moving[:, f], raw[:, f], last)
        out[:, f] = last
    return out


def points_in_boxes(pts_P2: torch.Tensor, boxes_N5: torch.Tensor) -> torch.Tensor:
    """(..., P, 2) points x (..., N, 5) boxes [x, y, length, width, yaw] -> (..., P, N) bool (inside)."""
    p = pts_P2.to(torch.float64)[..., :, None, :]  # (..., P, 1, 2)
    b = boxes_N5.to(torch.float64)[..., None, :, :]  # (..., 1, N, 5)
    dx = p[..., 0] - b[..., 0]
    dy = p[..., 1] - b[..., 1]
    c, s = torch.cos(b[..., 4]), torch.sin(b[..., 4])
    u = c * dx + s * dy  # along the heading
    v = -s * dx + c * dy
    return (u.abs() <= b[..., 2] / 2) & (v.abs() <= b[..., 3] / 2)


def rasterize_boxes_bev(boxes_N8: np.ndarray | torch.Tensor, bev: BEVSpec = BEVSpec()) -> torch.Tensor:
    """Full (size, size) bool raster of agent boxes (rows = x cells, cols = y cells).

    The reference implementation of the raster rule; :func:`box_collisions` evaluates the same
    rule only on the cells around the ego, and a test checks they agree.
    """
    boxes = torch.as_tensor(np.asarray(boxes_N8, dtype=np.float64)).reshape(-1, 8)
    n = bev.size
    if boxes.shape[0] == 0:
        return torch.zeros(n, n, dtype=torch.bool)
    ij = torch.stack(torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij"), dim=-1).reshape(-1, 2)
    centers = bev.center_of(ij)
    b5 = boxes[:, [0, 1, 3, 4, 6]]
    inside = points_in_boxes(centers, b5).any(dim=-1).reshape(n, n)
    cc = bev.cell_of(boxes[:, :2])
    ok = (cc >= 0).all(-1) & (cc < n).all(-1)
    inside[cc[ok, 0], cc[ok, 1]] = True
    return inside


def _pad_agents(agents: Sequence[np.ndarray | None]) -> tuple[torch.Tensor, torch.Tensor]:
    """List of (N_i, 8) arrays -> ((M, Nmax, 8) float64, (M, Nmax) bool valid)."""
    m = len(agents)
    nmax = max([0] + [0 if a is None else len(a) for a in agents])
    out = torch.zeros(m, max(nmax, 1), 8, dtype=torch.float64)
    valid = torch.zeros(m, max(nmax, 1), dtype=torch.bool)
    for i, a in enumerate(agents):
        if a is not None and len(a):
            out[i, : len(a)] = torch.as_tensor(np.asarray(a, dtype=np.float64).reshape(-1, 8))
            valid[i, : len(a)] = True
    return out, valid


def box_collisions(
    traj_BF2: torch.Tensor,
    agents_BF: Sequence[Sequence[np.ndarray]],
    bev: BEVSpec = BEVSpec(),
    ego_length: float = EGO_LENGTH,
    ego_width: float = EGO_WIDTH,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Collisions of the ego box / centre point along ``traj`` with the agents of each future step.

    ``agents_BF[b][f]``: (N, 8) [x, y, z, l, w, h, yaw, label] of future step f in the last
    history frame's ego frame. Returns (box (B, F) bool, point (B, F) bool).
    """
    traj = traj_BF2.to(torch.float64)
    B, F, _ = traj.shape
    heading = headings_from_traj(traj)
    flat = [agents_BF[b][f] for b in range(B) for f in range(F)]
    A, A_valid = _pad_agents(flat)  # (B*F, N, 8)
    A5 = A[..., [0, 1, 3, 4, 6]]
    n = bev.size
    # candidate cells: a square around the ego centre cell wide enough for the ego box
    r = int(np.ceil((0.5 * np.hypot(ego_length, ego_width)) / bev.resolution)) + 1
    off = torch.arange(-r, r + 1)
    off2 = torch.stack(torch.meshgrid(off, off, indexing="ij"), dim=-1).reshape(-1, 2)  # (K, 2)
    ego_xy = traj.reshape(B * F, 2)
    c0 = bev.cell_of(ego_xy)  # (M, 2)
    cells = c0[:, None, :] + off2[None]  # (M, K, 2)
    in_grid = (cells >= 0).all(-1) & (cells < n).all(-1)
    centers = bev.center_of(cells)  # (M, K, 2)
    ego_box = torch.cat(
        [ego_xy, torch.full((B * F, 1), ego_length, dtype=torch.float64),
         torch.full((B * F, 1), ego_width, dtype=torch.float64), heading.reshape(B * F, 1)],
        dim=-1,
    )[:, None, :]  # (M, 1, 5)
    in_ego = points_in_boxes(centers, ego_box)[..., 0] & in_grid  # (M, K)
    in_agent = points_in_boxes(centers, A5) & A_valid[:, None, :]  # (M, K, N)
    agent_cells = bev.cell_of(A[..., :2])  # (M, N, 2)
    is_center_cell = (cells[:, :, None, :] == agent_cells[:, None, :, :]).all(-1) & A_valid[:, None, :]
    occupied = (in_agent | is_center_cell).any(-1) & in_grid  # (M, K)
    box = (in_ego & occupied).any(-1).reshape(B, F)
    centre_k = (off2 == 0).all(-1).nonzero()[0, 0]
    point = occupied[:, centre_k].reshape(B, F)
    return box, point


class PlanningAccumulator:
    """Streaming sums for L2 and collisions per future step."""

    def __init__(self, steps: int, bev: BEVSpec = BEVSpec()):
        self.steps = int(steps)
        self.bev = bev.validate()
        self.l2 = CountAccumulator({"l2_sum": (steps,)}, dtype=torch.float64)
        self.counts = CountAccumulator(
            {k: (steps,) for k in ("l2_n", "box_coll", "box_elig", "point_coll", "point_elig", "gt_box_coll",
                                   "gt_point_coll", "coll_n")}
        )
        self.windows = 0
        self.windows_without_agents = 0

    def update(self, pred_traj_BF2: torch.Tensor, gt_traj_BF2: torch.Tensor, valid_BF: torch.Tensor,
               agents: Sequence[Sequence[np.ndarray] | None] | None) -> None:
        """``agents[b]``: the window's list of T (N, 8) arrays (only the last F are used) or None."""
        pred = torch.as_tensor(pred_traj_BF2, dtype=torch.float64)
        gt = torch.as_tensor(gt_traj_BF2, dtype=torch.float64)
        valid = torch.as_tensor(valid_BF, dtype=torch.bool)
        B, F, _ = gt.shape
        if F != self.steps or pred.shape != gt.shape:
            raise ValueError(f"PlanningAccumulator.update: pred {tuple(pred.shape)} / gt {tuple(gt.shape)}, "
                             f"expected (B, {self.steps}, 2)")
        d = (pred - gt).norm(dim=-1)
        self.l2.add("l2_sum", torch.where(valid, d, torch.zeros_like(d)).sum(0))
        self.counts.add("l2_n", valid.sum(0))
        self.windows += B
        have = [b for b in range(B) if agents is not None and agents[b] is not None]
        self.windows_without_agents += B - len(have)
        if not have:
            return
        fut = [list(agents[b])[-F:] for b in have]
        sel = torch.as_tensor(have)
        box_p, pt_p = box_collisions(pred[sel], fut, self.bev)
        box_g, pt_g = box_collisions(gt[sel], fut, self.bev)
        v = valid[sel]
        self.counts.add("coll_n", v.sum(0))
        self.counts.add("gt_box_coll", (box_g & v).sum(0))
        self.counts.add("gt_point_coll", (pt_g & v).sum(0))
        eb = v & ~box_g
        ep = v & ~pt_g
        self.counts.add("box_elig", eb.sum(0))
        self.counts.add("point_elig", ep.sum(0))
        self.counts.add("box_coll", (box_p & eb).sum(0))
        self.counts.add("point_coll", (pt_p & ep).sum(0))

    def merge_(self, other: "PlanningAccumulator") -> "PlanningAccumulator":
        """Add another accumulator's sums (one scene's into the split's)."""
        if other.steps != self.steps:
            raise ValueError("PlanningAccumulator.merge_: accumulators of different steps")
        self.l2.values["l2_sum"] += other.l2["l2_sum"]
        for k, v in other.counts.values.items():
            self.counts.values[k] += v
        self.windows += other.windows
        self.windows_without_agents += other.windows_without_agents
        return self

    def all_reduce(self) -> "PlanningAccumulator":
        self.l2.all_reduce()
        self.counts.all_reduce()
        w = torch.tensor([self.windows, self.windows_without_agents], dtype=torch.int64)
        all_reduce_sum(w)
        self.windows, self.windows_without_agents = int(w[0]), int(w[1])
        return self

    @staticmethod
    def _ratio(num: torch.Tensor, den: torch.Tensor) -> list[float | None]:
        return [None if int(d) == 0 else float(n) / float(d) for n, d in zip(num.tolist(), den.tolist())]

    def compute(self) -> dict[str, Any]:
        """Per-step lists (metres; collision rates in percent)."""
        l2_at = self._ratio(self.l2["l2_sum"], self.counts["l2_n"])
        l2_upto = []
        for t in range(self.steps):
            vals = [v for v in l2_at[: t + 1] if v is not None]
            l2_upto.append(float(np.mean(vals)) if vals else None)
        out: dict[str, Any] = {"l2_at": l2_at, "l2_mean_upto": l2_upto}
        for var in ("box", "point"):
            coll = self.counts[f"{var}_coll"]
            elig = self.counts[f"{var}_elig"]
            at = self._ratio(coll * 100, elig)
            upto = self._ratio(torch.cumsum(coll, 0) * 100, torch.cumsum(elig, 0))
            out[f"collision_{var}"] = at
            out[f"collision_{var}_mean_upto"] = upto
            out[f"gt_collisions_excluded_{var}"] = [int(v) for v in self.counts[f"gt_{var}_coll"].tolist()]
        out["collision_steps"] = [int(v) for v in self.counts["coll_n"].tolist()]
        out["windows_without_agents"] = self.windows_without_agents
        return out


def _head(values: list, heads: dict[str, int], prefix: str, out: dict[str, Any]) -> None:
    for name, k in heads.items():
        out[f"{prefix}_{name}"] = values[k]
    sel = [values[k] for k in heads.values() if values[k] is not None]
    out[f"{prefix}_avg"] = float(np.mean(sel)) if sel else None


SCENE_KEYS = ("l2_n", "box_coll", "box_elig", "point_coll", "point_elig")


def scene_sums(names: list[str], accs: dict[str, PlanningAccumulator], steps: int) -> dict[str, Any]:
    """The report's ``"per_scene"`` block (occtens.eval.bootstrap), summed over ranks: per scene and
    future step the L2 sum and count of valid steps, and the collisions / eligible steps."""
    S = len(names)
    l2 = torch.zeros(S, steps, dtype=torch.float64)
    cnt = torch.zeros(len(SCENE_KEYS), S, steps, dtype=torch.int64)
    wins = torch.zeros(S, dtype=torch.int64)
    for i, name in enumerate(names):
        a = accs.get(name)
        if a is not None:
            l2[i] = a.l2["l2_sum"]
            cnt[:, i] = torch.stack([a.counts[k] for k in SCENE_KEYS])
            wins[i] = a.windows
    for t in (l2, cnt, wins):
        all_reduce_sum(t)
    out: dict[str, Any] = {"scenes": list(names), "windows": wins.tolist(), "l2_sum": l2.tolist()}
    out.update({k: cnt[j].tolist() for j, k in enumerate(SCENE_KEYS)})
    return out


def planning_report(acc: PlanningAccumulator, cfg: Any, num_windows: int, extra: dict[str, Any] | None = None,
                    per_scene: dict[str, Any] | None = None, resamples: int = DEFAULT_RESAMPLES,
                    ci_seed: int = 0) -> dict[str, Any]:
    """The JSON report of ``occtens eval planning``: per-step lists, 1/2/3 s values, averages; with
    ``per_scene`` sums also those and (``resamples`` > 0) the scene-bootstrap intervals ``"ci"``."""
    res = acc.compute()
    out = report_header(cfg, num_windows)
    heads = out["headline_steps"]
    out["ego_box"] = [EGO_LENGTH, EGO_WIDTH]
    out["bev"] = {"resolution": acc.bev.resolution, "half_extent": acc.bev.half_extent}
    for key in ("l2_at", "l2_mean_upto", "collision_box", "collision_box_mean_upto", "collision_point",
                "collision_point_mean_upto"):
        out[key] = res[key]
        _head(res[key], heads, key, out)
    for key in ("gt_collisions_excluded_box", "gt_collisions_excluded_point", "collision_steps",
                "windows_without_agents"):
        out[key] = res[key]
    if per_scene is not None:
        if resamples > 0:
            out["ci"] = bootstrap_ci(per_scene, heads, resamples, ci_seed)
        out["per_scene"] = per_scene
    if extra:
        out.update(extra)
    return out


@torch.no_grad()
def evaluate_planning(predictor: Any, dataset: Any, cfg: Any, collate_fn: Any = None, progress: bool = True,
                      bev: BEVSpec = BEVSpec(), resamples: int = DEFAULT_RESAMPLES, ci_seed: int = 0) -> dict[str, Any]:
    """Plan every window of ``dataset`` (this rank's share) with ``predictor`` and score the trajectories.

    Sums are kept per scene (the report's ``per_scene``), so ``resamples`` scene-bootstrap
    resamples drawn from ``ci_seed`` give every headline figure its 95 % interval (0: none)."""
    cfg.validate()
    F = cfg.future
    acc = PlanningAccumulator(F, bev)
    scene_acc: dict[str, PlanningAccumulator] = {}
    named = True
    name = getattr(predictor, "name", type(predictor).__name__)
    n = 0
    for batch in iterate_batches(dataset, cfg.batch_size, cfg.num_workers, collate_fn, progress, "planning"):
        out = predictor.predict(predictor_view(batch, predictor))
        if "traj" not in out:
            raise ValueError(f"predictor {name!r} returns no 'traj': it cannot be evaluated for planning")
        traj = torch.as_tensor(out["traj"]).to("cpu", torch.float64)
        B = batch["traj"].shape[0]
        if tuple(traj.shape) != (B, F, 2):
            raise ValueError(f"predictor {name!r} returned traj of shape {tuple(traj.shape)}, expected {(B, F, 2)}")
        groups = scene_groups(batch) if named else None
        if groups is None:
            named = False
            acc.update(traj, batch["traj"], batch["traj_valid"], batch["agents"])
        else:
            for scene, rows in groups:
                sel = slice(None) if len(rows) == B else torch.as_tensor(rows)
                agents = batch["agents"]
                scene_acc.setdefault(scene, PlanningAccumulator(F, bev)).update(
                    traj[sel], batch["traj"][sel], batch["traj_valid"][sel],
                    agents if len(rows) == B or agents is None else [agents[b] for b in rows])
        n += B
    per_scene = None
    if named:  # every rank stacks its scenes in one order; summed over ranks there
        names = all_scene_names(scene_acc)
        per_scene = scene_sums(names, scene_acc, F) if names else None
    for a in scene_acc.values():
        acc.merge_(a)
    acc.all_reduce()
    return planning_report(acc, cfg, count_all(n), {"predictor": name, "poses": pose_kind(predictor)},
                           per_scene=per_scene, resamples=resamples, ci_seed=ci_seed)
