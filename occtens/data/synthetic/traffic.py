"""Agents of one synthetic world and their motion: the ego, traffic, walkers, parked vehicles.

Vehicles (the ego included, at index 0) follow their :class:`~.network.Route` with the
Intelligent Driver Model: each keeps a desired speed, slows for curves, queues behind whatever
is in its corridor ahead (vehicles, trailers, pedestrians on a crosswalk), and stops at red
lights. That gives the ego a non-trivial motion distribution for free: cruising at varied
speeds, braking, stopping and starting, turning, changing lanes. Walkers (pedestrians, some
cyclists) move kinematically along sidewalks with pauses and cross streets on crosswalks.
Trailers ride behind their truck on the same route.

Everything is vectorized over agents; the loop is over 0.1 s substeps only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from occtens.data.stats import REAL_BAND, ego_motion_rows, ego_step_motion

from .network import DS, PARK_W, Network, Route, Street, build_route, sidewalk_route

__all__ = ["C", "SIZES", "EGO_BAND", "Trajectories", "StaticAgent", "simulate_world", "agent_size"]

# Occ3D-nuScenes class ids
C = dict(
    others=0, barrier=1, bicycle=2, bus=3, car=4, construction_vehicle=5, motorcycle=6, pedestrian=7,
    traffic_cone=8, trailer=9, truck=10, driveable_surface=11, other_flat=12, sidewalk=13, terrain=14,
    manmade=15, vegetation=16, free=17,
)

# (length, width, height) means and jitter (m)
SIZES = {
    C["car"]: ((4.5, 1.9, 1.6), (0.4, 0.1, 0.15)),
    C["truck"]: ((7.5, 2.5, 3.1), (1.5, 0.1, 0.3)),
    C["bus"]: ((11.5, 2.9, 3.3), (1.0, 0.05, 0.15)),
    C["trailer"]: ((8.5, 2.55, 3.3), (1.5, 0.05, 0.2)),
    C["construction_vehicle"]: ((6.5, 2.8, 3.2), (1.0, 0.2, 0.4)),
    C["motorcycle"]: ((2.1, 0.8, 1.45), (0.15, 0.05, 0.1)),
    C["bicycle"]: ((1.8, 0.6, 1.55), (0.1, 0.05, 0.1)),
    C["pedestrian"]: ((0.7, 0.65, 1.72), (0.1, 0.08, 0.12)),
}

# kerbside parking: a car every PARK_GAP metres (start to start; a parallel stall is 6-7 m), a
# fifth of the stalls free: city kerbs are mostly full (Boston's and Singapore's are), so the
# sidewalk behind them is hidden from the low beams of a passing lidar
PARK_GAP = (5.5, 9.0)
PARK_FREE = 0.2
# m between walkers along each sidewalk (start of the gap draw): the fixture's 81 keyframes hold
# 14 pedestrians within 40 m of the ego on average (17 annotated), a city centre's sidewalks
WALKER_GAP = (6.0, 30.0)
EGO_GREEN = 0.9  # chance that the ego's light is green when it arrives (_green_wave)
STANDING_PEDESTRIANS = 1 / 3
PARKED_BICYCLES = 0.8
SUBSTEP = 0.25  # s (IDM is stable at this step for these accelerations)
# The ego's drive is held to the real range of the ego rows of the statistics table, narrowed by a
# tenth of its width on each side: a world pools its scenes' steps, and a pooled percentile lies
# between its scenes' (up to interpolation), so scenes inside this band keep every world inside
# the real one. EGO_ATTEMPTS bounds the redraws (simulate_world).
EGO_BAND = {k: (REAL_BAND[k][0] + (REAL_BAND[k][1] - REAL_BAND[k][0]) / 10, REAL_BAND[k][1] - (REAL_BAND[k][1] - REAL_BAND[k][0]) / 10)
            for k in ("ego_yaw_rate_p90_dps", "ego_speed_median_mps")}
EGO_ATTEMPTS = 50


def agent_size(rng: np.random.Generator, label: int) -> tuple[float, float, float]:
    (l, w, h), (jl, jw, jh) = SIZES[label]
    return (
        float(l + jl * rng.uniform(-1, 1)),
        float(w + jw * rng.uniform(-1, 1)),
        float(h + jh * rng.uniform(-1, 1)),
    )


@dataclass
class StaticAgent:
    label: int
    x: float
    y: float
    yaw: float
    size: tuple[float, float, float]


@dataclass
class Trajectories:
    """Poses of every moving agent at every output frame (index 0 = the ego)."""

    labels: np.ndarray  # (N,) int, the ego's entry is car
    sizes: np.ndarray  # (N, 3) length, width, height
    xy: np.ndarray  # (N, T, 2)
    yaw: np.ndarray  # (N, T)
    speed: np.ndarray  # (N, T)


def _route_arrays(routes: list[Route]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    P = max(len(r.xy) for r in routes)
    n = len(routes)
    xy = np.zeros((n, P, 2))
    hd = np.zeros((n, P))
    vl = np.zeros((n, P))
    ln = np.zeros(n)
    for i, r in enumerate(routes):
        k = len(r.xy)
        xy[i, :k] = r.xy
        xy[i, k:] = r.xy[-1]
        hd[i, :k] = r.heading
        hd[i, k:] = r.heading[-1]
        vl[i, :k] = r.vlimit
        vl[i, k:] = 0.0  # end of route: stop
        ln[i] = (k - 1) * DS
    return xy, hd, vl, ln


def _at(xy: np.ndarray, hd: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 2) and headings (N,) of every route at arc length s (N,)."""
    P = xy.shape[1]
    f = np.clip(s / DS, 0.0, P - 1.000001)
    i0 = np.floor(f).astype(np.int64)
    w = (f - i0)[:, None]
    rows = np.arange(len(s))
    p = xy[rows, i0] * (1 - w) + xy[rows, i0 + 1] * w
    h0, h1 = hd[rows, i0], hd[rows, i0 + 1]
    dh = np.arctan2(np.sin(h1 - h0), np.cos(h1 - h0))
    return p, h0 + dh * w[:, 0]


def _spawn_u(rng: np.random.Generator, lo: float, hi: float, gap_lo: float, gap_hi: float) -> list[float]:
    out = []
    u = lo + float(rng.uniform(0, gap_hi))
    while u < hi:
        out.append(u)
        u += float(rng.uniform(gap_lo, gap_hi))
    return out


def _near_crossing(net: Network, sid: int, u: float, margin: float) -> bool:
    cu = net.cross_u[sid]
    for k, uc in enumerate(cu):
        other = net.street(int(net.cross_sid[sid][k]))
        if abs(u - uc) < other.outer + margin:
            return True
    return False


@dataclass
class _Spawned:
    """Everything spawned in a world before simulation (index 0 of the vehicle lists = the ego)."""

    routes: list[Route]
    labels: list[int]
    sizes: list[tuple[float, float, float]]
    v0s: list[float]  # desired speeds
    vinit: list[float]
    trailers: list[tuple[int, float, tuple[float, float, float]]] = field(default_factory=list)  # (truck, lag, size)
    statics: list[StaticAgent] = field(default_factory=list)
    zones: list[tuple[int, int, float, float]] = field(default_factory=list)  # (sid, side, u_from, u_to)
    walkers: list[tuple[Route, int, tuple[float, float, float], float]] = field(default_factory=list)
    ego_amax: float = 1.6  # m/s^2, the ego's maximum acceleration (other vehicles: 1.6)


def _spawn_ego(net: Network, rng: np.random.Generator, duration: float) -> tuple[Route, float, float]:
    """The ego's route (long enough for the scene at its desired speed), desired and initial speed."""
    ego_v0 = float(rng.uniform(8.0, 16.0))
    near = [s for s in net.streets if abs(s.base) < 60.0]
    wide = [s for s in near if s.lanes > 1]
    if wide and rng.random() < 0.6:  # multi-lane streets more often: room for lane changes
        near = wide
    st = near[int(rng.integers(len(near)))]
    d = int(rng.choice([-1, 1]))
    lane = int(rng.integers(st.lanes))
    # start on the approach to an intersection near the origin, so most scenes hold a turn or a
    # crossing (nuScenes scenes were picked for that: the fixture's yaw-rate p90 is 21 deg/s)
    cu = net.cross_u[st.sid]
    u_c = float(cu[np.argmin(np.abs(cu - float(rng.uniform(-40.0, 40.0))))])
    u0 = u_c - d * float(rng.uniform(8.0, 40.0))
    while _near_crossing(net, st.sid, u0, 4.0):
        u0 -= d * 7.0
    ego_route = build_route(net, rng, st.sid, d, lane, u0, ego_v0 * 1.25 * duration + 60.0, lane_change_p=0.7, turn_p=0.9, wobble=0.4)
    ego_v_init = 0.0 if rng.random() < 0.1 else ego_v0 * float(rng.uniform(0.4, 1.0))
    return ego_route, ego_v0, ego_v_init


def _spawn_moving(
    net: Network, rng: np.random.Generator, s: Street, ulo: float, uhi: float, duration: float,
    ego_xy0: np.ndarray, sp: _Spawned,
) -> None:
    """Vehicles in every travel lane of ``s`` (cars, trucks, buses, motorcycles, cyclists,
    construction vehicles, trucks with trailers), each with its own route and desired speed."""
    for dd in (-1, 1):
        for ln in range(s.lanes):
            for u in _spawn_u(rng, ulo, uhi, 18.0, 75.0):
                if _near_crossing(net, s.sid, u, 3.0):
                    continue
                p = s.centre(u) + s.lane_offset(dd, ln)
                xy = s.to_world(np.array([u]), np.array([p]))[0]
                if np.hypot(*(xy - ego_xy0)) < 14.0:
                    continue
                r = rng.random()
                lab = (
                    C["car"] if r < 0.70 else C["truck"] if r < 0.80 else C["bus"] if r < 0.86
                    else C["motorcycle"] if r < 0.91 else C["bicycle"] if r < 0.94
                    else C["construction_vehicle"] if r < 0.96 else -1  # -1: truck + trailer
                )
                v0 = float(rng.uniform(6.0, 15.0))
                if lab == C["bicycle"]:
                    v0 = float(rng.uniform(3.5, 6.0))
                elif lab in (C["bus"], C["construction_vehicle"]):
                    v0 = float(rng.uniform(5.0, 11.0))
                if lab == -1:
                    tsize = agent_size(rng, C["truck"])
                    tsize = (5.8, tsize[1], tsize[2])
                    trsize = agent_size(rng, C["trailer"])
                    lag = tsize[0] / 2 + trsize[0] / 2 + 0.6
                    u_back = u - dd * lag
                    route = build_route(net, rng, s.sid, dd, ln, u_back, v0 * duration + lag + 40.0, turn_p=0.3)
                    sp.routes.append(route)
                    sp.labels.append(C["truck"])
                    sp.sizes.append(tsize)
                    sp.v0s.append(v0)
                    sp.vinit.append(v0 * float(rng.uniform(0.3, 1.0)))
                    # the trailer rides `lag` behind the truck on its route (not IDM-driven)
                    sp.trailers.append((len(sp.routes) - 1, lag, trsize))
                    continue
                size = agent_size(rng, lab)
                route = build_route(net, rng, s.sid, dd, ln, u, v0 * 1.1 * duration + 40.0, turn_p=0.4)
                sp.routes.append(route)
                sp.labels.append(lab)
                sp.sizes.append(size)
                sp.v0s.append(v0)
                sp.vinit.append(v0 * float(rng.uniform(0.3, 1.0)))


def _spawn_parked(rng: np.random.Generator, net: Network, s: Street, ulo: float, uhi: float, sp: _Spawned) -> None:
    """Parked vehicles along the parking lanes of ``s``, and construction zones on some of them."""
    for side in (-1, 1):
        if not (s.park_pos if side > 0 else s.park_neg):
            continue
        zone = None
        if rng.random() < 0.3:
            zu = float(rng.uniform(ulo + 20, max(ulo + 21, uhi - 40)))
            zone = (zu, zu + float(rng.uniform(18.0, 35.0)))
            # never at an intersection: turning traffic cuts the corner through the parking lane
            if any(_near_crossing(net, s.sid, u, 8.0) for u in np.arange(zone[0] - 4.0, zone[1] + 4.0, 2.0)):
                zone = None
            else:
                sp.zones.append((s.sid, side, zone[0], zone[1]))
        off = side * (s.travel_half + PARK_W / 2)
        dd = side if s.axis == 1 else -side  # parked along the travel direction of that side
        yaw0 = s.heading(dd)
        for u in _spawn_u(rng, ulo, uhi, *PARK_GAP):
            if _near_crossing(net, s.sid, u, 6.0):
                continue
            if zone is not None and zone[0] - 4 < u < zone[1] + 4:
                continue
            if rng.random() < PARK_FREE:
                continue
            r = rng.random()
            lab = (
                C["car"] if r < 0.86 else C["truck"] if r < 0.91 else C["trailer"] if r < 0.94
                else C["motorcycle"] if r < 0.98 else C["bus"]
            )
            size = agent_size(rng, lab)
            if size[0] > 6.0 and rng.random() < 0.5:
                continue
            p = s.centre(u) + off + float(rng.uniform(-0.15, 0.15))
            xy = s.to_world(np.array([u]), np.array([p]))[0]
            yaw = yaw0 + float(np.arctan(s.slope(u))) * (1 if s.axis == 0 else -1) + float(rng.uniform(-0.04, 0.04))
            sp.statics.append(StaticAgent(lab, float(xy[0]), float(xy[1]), float(yaw), size))
        if zone is not None:
            uc = (zone[0] + zone[1]) / 2
            p = s.centre(uc) + off
            xy = s.to_world(np.array([uc]), np.array([p]))[0]
            sp.statics.append(StaticAgent(C["construction_vehicle"], float(xy[0]), float(xy[1]), yaw0, agent_size(rng, C["construction_vehicle"])))


def _spawn_walkers(
    net: Network, rng: np.random.Generator, s: Street, ulo: float, uhi: float, duration: float, sp: _Spawned
) -> None:
    """Pedestrians and cyclists on both sidewalks of ``s`` (they cross side streets on the
    crosswalks, where vehicles yield to them: walkers are obstacles in the IDM). As in nuScenes,
    a third of the pedestrians stand still all along (waiting, talking; others pause) and most
    bicycles are parked."""
    for side in (-1, 1):
        for u in _spawn_u(rng, ulo, uhi, *WALKER_GAP):
            ped = rng.random() < 0.85
            lab = C["pedestrian"] if ped else C["bicycle"]
            size = agent_size(rng, lab)
            dd = int(rng.choice([-1, 1]))
            frac = float(rng.uniform(0.25, 0.75))
            if not ped and rng.random() < PARKED_BICYCLES:
                p = s.edge(side) + s.verge + 0.5
                xy = s.to_world(np.array([u]), np.array([s.centre(u) + side * p]))[0]
                yaw = s.heading(dd) + float(rng.uniform(-0.3, 0.3))
                sp.statics.append(StaticAgent(lab, float(xy[0]), float(xy[1]), yaw, size))
                continue
            # nobody stands on a crosswalk (traffic would wait behind them for the whole scene)
            standing = ped and rng.random() < STANDING_PEDESTRIANS and not _near_crossing(net, s.sid, u, 3.0)
            spd = 0.0 if standing else float(rng.uniform(0.8, 1.7)) if ped else float(rng.uniform(2.5, 5.0))
            route = sidewalk_route(s, side, frac, dd, u, spd * duration + 5.0)
            sp.walkers.append((route, lab, size, spd))


def _ego_alone(net: Network, rng: np.random.Generator, duration: float) -> _Spawned:
    """The ego (index 0) with nothing else spawned yet: its route, speeds and acceleration."""
    ego_route, ego_v0, ego_v_init = _spawn_ego(net, rng, duration)
    return _Spawned(routes=[ego_route], labels=[C["car"]], sizes=[(4.08, 1.85, 1.6)], v0s=[ego_v0], vinit=[ego_v_init],
                    ego_amax=float(rng.uniform(1.2, 2.4)))


def _spawn_traffic(net: Network, rng: np.random.Generator, duration: float, sp: _Spawned) -> _Spawned:
    """Every street's traffic, parked vehicles and walkers in the region the ego (``sp``, alone)
    can reach in ``duration`` plus the view radius, added to ``sp``."""
    ego_route, ego_v0 = sp.routes[0], sp.v0s[0]
    reach = min(len(ego_route.xy) - 1, int((ego_v0 * 1.25 * duration + 10.0) / DS))
    pts = ego_route.xy[: reach + 1]
    lo = pts.min(0) - 65.0
    hi = pts.max(0) + 65.0
    for st in net.streets:
        # the u-range of this street inside the region (skip streets that miss it)
        p_lo, p_hi, u_lo, u_hi = (lo[1], hi[1], lo[0], hi[0]) if st.axis == 0 else (lo[0], hi[0], lo[1], hi[1])
        c_lo, c_hi = st.p_range(u_lo, u_hi)
        if c_hi < p_lo - 20 or c_lo > p_hi + 20:
            continue
        _spawn_moving(net, rng, st, u_lo, u_hi, duration, ego_route.xy[0], sp)
        _spawn_parked(rng, net, st, u_lo, u_hi, sp)
        _spawn_walkers(net, rng, st, u_lo, u_hi, duration, sp)
    return sp


def _green_wave(net: Network, rng: np.random.Generator, route: Route, v0: float) -> None:
    """Most of the time the ego arrives at its lights on green: the light's phase is shifted so
    that, at the ego's estimated arrival, its approach is mid-green. (nuScenes scenes were chosen
    for their driving; the fixture's ego never waits.) Changes the network's schedule, so every
    vehicle still sees one consistent set of lights."""
    for s_stop, key, axis in route.stops:
        if rng.random() >= EGO_GREEN:
            continue
        cyc, split = net.light_cycle[key], net.light_split[key]
        switch = cyc * split
        target = 0.4 * (switch - 2.5) if axis == 0 else switch + 0.4 * (cyc - switch - 2.5)
        net.light_offset[key] = float((target - s_stop / (0.8 * v0)) % cyc)


@dataclass
class _StopLines:
    """Per (vehicle, stop on its route): arc length and the light's schedule (cycle inf = no light)."""

    s: np.ndarray  # (n, K)
    cycle: np.ndarray
    offset: np.ndarray
    split: np.ndarray
    axis: np.ndarray

    @classmethod
    def of(cls, net: Network, routes: list[Route]) -> "_StopLines":
        n, K = len(routes), max(1, max(len(r.stops) for r in routes))
        out = cls(np.full((n, K), np.inf), np.full((n, K), np.inf), np.zeros((n, K)), np.full((n, K), 0.5),
                  np.zeros((n, K), dtype=np.int64))
        for i, r in enumerate(routes):
            for k, (sv, key, axis) in enumerate(r.stops):
                if key in net.light_cycle:
                    out.s[i, k], out.cycle[i, k] = sv, net.light_cycle[key]
                    out.offset[i, k], out.split[i, k], out.axis[i, k] = net.light_offset[key], net.light_split[key], axis
        return out

    def gap(self, t: float, s_pos: np.ndarray, L: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(n,) distance to the nearest red stop line ahead (inf: none), ignoring lines too close
        to stop at comfortably (the vehicle goes through on amber)."""
        has = np.isfinite(self.cycle)
        cyc = np.where(has, self.cycle, 1.0)
        ph = (t + self.offset) % cyc
        switch = cyc * self.split
        green = np.where(self.axis == 0, ph < switch - 2.5, (ph >= switch) & (ph < cyc - 2.5))
        ds = self.s - s_pos[:, None] - L[:, None] / 2
        active = has & ~green & (ds > -0.5) & (ds < 70.0) & (ds > (v**2 / 8.0 - 1.0)[:, None])
        return np.where(active, np.maximum(ds, 0.05), np.inf).min(axis=1)


@dataclass
class _Walkers:
    """Walkers' routes and arc lengths on the substep clock (kinematic, with pauses)."""

    xy: np.ndarray
    hd: np.ndarray
    s: np.ndarray  # (nw, steps + 1)
    sizes: np.ndarray  # (nw, 3)

    @classmethod
    def of(cls, rng: np.random.Generator, walkers: list, steps: int, duration: float) -> "_Walkers | None":
        if not walkers:
            return None
        nw = len(walkers)
        W_xy, W_hd, _, W_len = _route_arrays([w[0] for w in walkers])
        spd = np.array([w[3] for w in walkers])
        tgrid = np.arange(steps + 1) * SUBSTEP
        moving = np.ones((nw, steps + 1))
        for i in range(nw):
            if rng.random() < 0.4:
                t0 = float(rng.uniform(0, max(duration, 1.0)))
                moving[i, (tgrid >= t0) & (tgrid < t0 + float(rng.uniform(2.0, 8.0)))] = 0.0
        ws = np.concatenate([np.zeros((nw, 1)), np.cumsum(moving[:, :-1] * spd[:, None] * SUBSTEP, 1)], 1)
        return cls(W_xy, W_hd, np.minimum(ws, W_len[:, None]), np.array([w[2] for w in walkers]))


def _obstacles(pos, hd, v, L, W, tpos, thd, ti, trailers, walk: _Walkers | None, step: int):
    """Everything a vehicle can queue behind: (positions, lengths, widths, headings, speeds)."""
    o_pos, o_hd, o_v = [pos, tpos], [hd, thd], [v, v[ti]]
    o_len = [L, np.array([tr[2][0] for tr in trailers]) if trailers else np.zeros(0)]
    o_wid = [W, np.array([tr[2][1] for tr in trailers]) if trailers else np.zeros(0)]
    if walk is not None:
        wp, wh = _at(walk.xy, walk.hd, walk.s[:, step])
        o_pos.append(wp)
        o_len.append(walk.sizes[:, 0])
        o_wid.append(walk.sizes[:, 1])
        o_hd.append(wh)
        o_v.append(np.zeros(len(wp)))
    return tuple(np.concatenate(x) for x in (o_pos, o_len, o_wid, o_hd, o_v))


def _leader(pos, hd, s_pos, R_vl, L, W, obs, n_trailers: int, ti: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n,) gap to the nearest obstacle in each vehicle's corridor ahead (inf: none) and its speed
    along the vehicle's heading."""
    op, ol, ow, oh, ov = obs
    n = len(pos)
    rel = op[None, :, :] - pos[:, None, :]  # (n, M, 2)
    c, sn = np.cos(hd)[:, None], np.sin(hd)[:, None]
    lx = rel[..., 0] * c + rel[..., 1] * sn
    ly = -rel[..., 0] * sn + rel[..., 1] * c
    cosdh = np.cos(oh[None, :] - hd[:, None])
    cand = (lx > 0.1) & (np.abs(ly) < (W[:, None] + ow[None, :]) / 2 + 0.35) & (lx < 80.0)
    # oncoming traffic in the corridor ahead is a turning conflict: the turning vehicle yields
    # (a straight one does not, nor does the one with the lower index when both turn, so
    # two vehicles never wait for each other)
    f_here = np.clip(s_pos / DS, 0, R_vl.shape[1] - 1).astype(int)
    turning = R_vl[np.arange(n), f_here] < 9.0
    idx_o = np.concatenate([np.arange(n), np.full(len(op) - n, -1)])
    turning_o = np.concatenate([turning, np.zeros(len(op) - n, bool)])
    yields = turning[:, None] & (~turning_o[None, :] | (np.arange(n)[:, None] > idx_o[None, :]))
    cand &= (cosdh > -0.5) | yields
    cand[np.arange(n), np.arange(n)] = False
    if n_trailers:  # a truck does not follow its own trailer (which is behind it anyway)
        cand[ti, n + np.arange(n_trailers)] = False
    gap = np.where(cand, lx - (L[:, None] + ol[None, :]) / 2, np.inf)
    j = np.argmin(gap, axis=1)
    g = gap[np.arange(n), j]
    return g, np.where(np.isfinite(g), ov[j] * np.clip(cosdh[np.arange(n), j], 0, 1), 0.0)


def _idm(v, g, vl, v_des, amax_i) -> np.ndarray:
    """Intelligent Driver Model acceleration (comfortable braking 2.5, jam distance 2.2 m, headway 1.3 s)."""
    bcomf, s0, thw = 2.5, 2.2, 1.3
    sstar = s0 + v * thw + v * (v - vl) / (2 * np.sqrt(amax_i * bcomf))
    ratio = np.where(np.isfinite(g), np.maximum(sstar, 0.0) / np.maximum(g, 0.05), 0.0)
    return np.clip(amax_i * (1 - (v / v_des) ** 4 - ratio**2), -7.5, amax_i)


@dataclass
class _Drive:
    """Output of the vehicle simulation at the keyframes: vehicles and trailers, (n, T, ...)."""

    veh_xy: np.ndarray
    veh_yaw: np.ndarray
    veh_v: np.ndarray
    tr_xy: np.ndarray
    tr_yaw: np.ndarray
    tr_v: np.ndarray
    ego_s_end: float


def _drive(net, sp: _Spawned, walk: _Walkers | None, ego_event, frames: int, dt_frame: float, steps: int) -> _Drive:
    """Simulate the vehicles (IDM) on the substep clock and record them at every keyframe."""
    routes, trailers = sp.routes, sp.trailers
    n = len(routes)
    R_xy, R_hd, R_vl, R_len = _route_arrays(routes)
    L = np.array([sz[0] for sz in sp.sizes])
    W = np.array([sz[1] for sz in sp.sizes])
    v0 = np.array(sp.v0s)
    s_pos = np.zeros(n)
    for tp in trailers:
        s_pos[tp[0]] = tp[1]
    v = np.array(sp.vinit)
    lights = _StopLines.of(net, routes)
    out_idx = np.round(np.arange(frames) * dt_frame / SUBSTEP).astype(int)
    nt = len(trailers)
    out = _Drive(np.zeros((n, frames, 2)), np.zeros((n, frames)), np.zeros((n, frames)),
                 np.zeros((nt, frames, 2)), np.zeros((nt, frames)), np.zeros((nt, frames)), 0.0)
    amax_i = np.full(n, 1.6)
    amax_i[0] = sp.ego_amax
    ti = np.array([tr[0] for tr in trailers], dtype=int)
    tlag = np.array([tr[1] for tr in trailers])
    out_k = 0
    for step in range(steps + 1):
        t = step * SUBSTEP
        pos, hd = _at(R_xy, R_hd, s_pos)
        tpos, thd = _at(R_xy[ti], R_hd[ti], np.maximum(s_pos[ti] - tlag, 0.0)) if nt else (np.zeros((0, 2)), np.zeros(0))
        if out_k < frames and step == out_idx[out_k]:
            out.veh_xy[:, out_k], out.veh_yaw[:, out_k], out.veh_v[:, out_k] = pos, hd, v
            if nt:
                out.tr_xy[:, out_k], out.tr_yaw[:, out_k], out.tr_v[:, out_k] = tpos, thd, v[ti]
            out_k += 1
        if step == steps:
            break
        obs = _obstacles(pos, hd, v, L, W, tpos, thd, ti, trailers, walk, step)
        g, vl = _leader(pos, hd, s_pos, R_vl, L, W, obs, nt, ti)
        gstop = lights.gap(t, s_pos, L, v)
        closer = gstop < g
        g = np.where(closer, gstop, g)
        vl = np.where(closer, 0.0, vl)
        if ego_event is not None and ego_event[0] <= t < ego_event[1]:
            g[0] = min(g[0], max(4.0 + v[0] ** 2 / (2 * 3.0) - (t - ego_event[0]) * v[0], 0.05))
            vl[0] = 0.0
        # curve speed limit at the current position
        f = np.clip(s_pos / DS, 0, R_vl.shape[1] - 1).astype(int)
        v_des = np.maximum(np.minimum(v0, R_vl[np.arange(n), f]), 0.5)
        v = np.maximum(v + _idm(v, g, vl, v_des, amax_i) * SUBSTEP, 0.0)
        s_pos = np.minimum(s_pos + v * SUBSTEP, R_len)
    out.ego_s_end = float(s_pos[0])
    return out


def _walker_frames(walk: _Walkers, frames: int, dt_frame: float, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Walkers' positions, headings and speeds at the keyframes."""
    out_idx = np.round(np.arange(frames) * dt_frame / SUBSTEP).astype(int)
    nw = len(walk.s)
    wxy, wyaw, wv = np.zeros((nw, frames, 2)), np.zeros((nw, frames)), np.zeros((nw, frames))
    wspeed = np.gradient(walk.s, axis=1) / SUBSTEP if steps > 0 else np.zeros_like(walk.s)
    for k, st_i in enumerate(out_idx):
        wxy[:, k], wyaw[:, k] = _at(walk.xy, walk.hd, walk.s[:, st_i])
        wv[:, k] = wspeed[:, st_i]
    return wxy, wyaw, wv


def _ego_in_band(xy_T2: np.ndarray, yaw_T: np.ndarray, dt_frame: float) -> bool:
    """Whether an ego drive's keyframes give ego rows (:func:`occtens.data.stats.ego_motion_rows`,
    as ``occtens data stats`` measures the written poses) inside ``EGO_BAND``; a single keyframe has
    no motion to check."""
    if len(yaw_T) < 2:
        return True
    rows = ego_motion_rows(*ego_step_motion(xy_T2, yaw_T, dt_frame))
    return all(EGO_BAND[k][0] <= v <= EGO_BAND[k][1] for k, v in rows.items())


def _ego_event(rng: np.random.Generator, duration: float) -> tuple[float, float] | None:
    """An extra stop for the ego now and then (yielding, a jam ahead): (t_from, t_to)."""
    if rng.random() < 0.1 and duration > 6:
        t_from = float(rng.uniform(1.0, duration * 0.6))
        return t_from, t_from + float(rng.uniform(2.0, 5.0))
    return None


def simulate_world(
    net: Network, rng: np.random.Generator, frames: int, dt_frame: float, held: int | None = None
) -> tuple[Trajectories, list[StaticAgent], dict]:
    """Spawn the ego and the other agents near the ego's route and simulate ``frames`` keyframes.

    The ego's drive over the first ``held`` keyframes (default: all; the ones a dataset writes) is
    redrawn until its yaw-rate p90 and median speed lie inside the real range (``EGO_BAND``), at
    most ``EGO_ATTEMPTS`` times (the last draw is kept whatever it gives): a random route in a
    random city is a straight cruise as often as not, while real scenes (nuScenes picked them for
    their driving) turn, brake and wait, and a small world of one or two such cruises is far outside
    the real range. Each draw is checked on the ego alone first (cheap: one vehicle), then with the
    traffic spawned around it (whose leaders and crossing pedestrians can slow it).

    Returns the trajectories of moving agents (ego first), the static (parked) agents, and facts
    for the painter and the summary: ``zones`` (construction zones), ``ego_events`` (turns and
    lane changes the ego made within the scene) and ``ego_in_band`` (False: no draw was inside the band, the last is kept; some street layouts hold no such drive near the origin, and :func:`~.generate.generate_scene` then draws another one).
    """
    duration = (frames - 1) * dt_frame
    held = frames if held is None else held
    steps = int(round(duration / SUBSTEP))
    offsets = dict(net.light_offset)
    in_band = False  # whether the kept draw is in the band
    for draw in range(1, EGO_ATTEMPTS + 1):
        last = draw == EGO_ATTEMPTS
        net.light_offset = dict(offsets)  # the green wave of an earlier draw is undone
        sp = _ego_alone(net, rng, duration)
        _green_wave(net, rng, sp.routes[0], sp.v0s[0])
        ego_event = _ego_event(rng, duration)
        alone = _drive(net, sp, None, ego_event, held, dt_frame, int(round((held - 1) * dt_frame / SUBSTEP)))
        if not last and not _ego_in_band(alone.veh_xy[0], alone.veh_yaw[0], dt_frame):
            continue
        _spawn_traffic(net, rng, duration, sp)
        walk = _Walkers.of(rng, sp.walkers, steps, duration)
        drive = _drive(net, sp, walk, ego_event, frames, dt_frame, steps)
        in_band = _ego_in_band(drive.veh_xy[0, :held], drive.veh_yaw[0, :held], dt_frame)
        if in_band or last:
            break
    parts = [(drive.veh_xy, drive.veh_yaw, drive.veh_v), (drive.tr_xy, drive.tr_yaw, drive.tr_v)]
    if walk is not None:
        parts.append(_walker_frames(walk, frames, dt_frame, steps))
    traj = Trajectories(
        labels=np.asarray(list(sp.labels) + [C["trailer"]] * len(sp.trailers) + [w[1] for w in sp.walkers], dtype=np.int64),
        sizes=np.asarray(list(sp.sizes) + [tr[2] for tr in sp.trailers] + [w[2] for w in sp.walkers], dtype=np.float64).reshape(-1, 3),
        xy=np.concatenate([p[0] for p in parts], 0),
        yaw=np.concatenate([p[1] for p in parts], 0),
        speed=np.concatenate([p[2] for p in parts], 0),
    )
    facts = {
        "zones": sp.zones,
        # what the ego actually did within the simulated time (for tests and summaries)
        "ego_events": [k for k, s in sp.routes[0].events if s <= drive.ego_s_end],
        "ego_in_band": in_band,
    }
    return traj, sp.statics, facts
