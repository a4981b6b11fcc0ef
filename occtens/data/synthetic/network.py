"""The road network of one synthetic world, and lane-following routes over it.

A world is a grid of streets with irregular spacing: streets "along x" (their centre line is
``y = c(x)``) and streets "along y" (``x = c(y)``), where ``c`` is a constant, a tilt shared by
the streets of one direction (so they meet the others at angles other than 90 degrees) and an
optional gentle sinusoid (curved streets). Each street has 1-2 travel lanes per direction, an optional
median, optional parking lanes, a grass verge and sidewalks. Right-hand traffic.

Everything here is analytic (a street is a handful of numbers), so the network can be large at
no cost; only the window around the ego route is rasterized later (world.py).

A :class:`Route` is a polyline resampled at a uniform arc-length step ``DS`` so that a vehicle's
position at arc length ``s`` is a constant-time gather (traffic.py simulates many at once).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LANE_W", "PARK_W", "DS", "Street", "Network", "Route", "make_network", "build_route", "sidewalk_route"]

LANE_W = 3.5  # m, travel lane width
PARK_W = 2.4  # m, parking lane width
DS = 0.5  # m, arc-length step of resampled routes
# share of streets lined with trees: the real frames hold 1-3 % vegetation voxels (more than
# manmade), most of it street trees, in both nuScenes cities (Boston, Singapore)
STREET_TREES = 0.8
A_LAT = 3.0  # m/s^2, comfortable lateral acceleration (speed limit in curves; urban turns take 2-4)
# m, length of a lane change (3.5 m across in about 3-5 s at urban speeds: 20 m at 5 m/s, 30 m at
# 8 m/s; the curve limit of the blend slows a fast driver), and the room it needs besides (3 m
# after the start of the stretch, 3 m at least before the stop line / turn entry)
LC_LEN = (20.0, 30.0)
LC_MARGIN = 6.0


@dataclass(frozen=True)
class Street:
    """One street. ``u`` runs along the street, ``p`` across it (world x/y depending on ``axis``)."""

    sid: int
    axis: int  # 0: runs along x (p = y), 1: runs along y (p = x)
    base: float
    amp: float
    wavelength: float
    phase: float
    lanes: int  # travel lanes per direction
    median: float  # m, 0 = none
    park_pos: bool  # parking lane on the +p side
    park_neg: bool  # parking lane on the -p side
    verge: float  # m of grass between road edge and sidewalk
    sidewalk: float  # m
    trees: bool  # street trees along the sidewalks
    tilt: float = 0.0  # dp/du of the centre line: streets meet at angles other than 90 degrees

    def centre(self, u: np.ndarray | float) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        return self.base + self.tilt * u + self.amp * np.sin(2 * np.pi * u / self.wavelength + self.phase)

    def slope(self, u: np.ndarray | float) -> np.ndarray:
        k = 2 * np.pi / self.wavelength
        return self.tilt + self.amp * k * np.cos(k * np.asarray(u, dtype=np.float64) + self.phase)

    def p_range(self, u_lo: float, u_hi: float) -> tuple[float, float]:
        """Bounds of the centre line's p over u in [u_lo, u_hi]."""
        a, b = self.base + self.tilt * u_lo, self.base + self.tilt * u_hi
        return min(a, b) - self.amp, max(a, b) + self.amp

    @property
    def travel_half(self) -> float:
        return self.median / 2 + self.lanes * LANE_W

    def edge(self, side: int) -> float:
        """Distance from the centre line to the road edge on side ``side`` (+1 = +p, -1 = -p)."""
        park = self.park_pos if side > 0 else self.park_neg
        return self.travel_half + (PARK_W if park else 0.0)

    @property
    def outer(self) -> float:
        """Distance from the centre line to the outer edge of the wider side's sidewalk."""
        return max(self.edge(1), self.edge(-1)) + self.verge + self.sidewalk

    def lane_offset(self, d: int, lane: int) -> float:
        """Signed p offset of lane ``lane`` (0 = next to the centre) for travel direction ``d``."""
        sgn = -d if self.axis == 0 else d  # right-hand traffic
        return sgn * (self.median / 2 + (lane + 0.5) * LANE_W)

    def to_world(self, u: np.ndarray, p: np.ndarray) -> np.ndarray:
        """(N,) u, p -> (N, 2) world x, y."""
        u = np.asarray(u, dtype=np.float64)
        p = np.asarray(p, dtype=np.float64)
        return np.stack([u, p], -1) if self.axis == 0 else np.stack([p, u], -1)

    def heading(self, d: int) -> float:
        """Nominal heading (rad) of travel direction ``d``."""
        if self.axis == 0:
            return 0.0 if d > 0 else math.pi
        return math.pi / 2 if d > 0 else -math.pi / 2


@dataclass
class Network:
    streets: list[Street]
    # intersection table: key (sid_axis0, sid_axis1) -> (x, y); traffic lights per intersection
    crossings: dict[tuple[int, int], tuple[float, float]]
    # traffic lights: cycle (s), phase offset and green split per intersection. Along-x traffic
    # has green for the first `split` of the cycle, along-y for the rest, each phase ending with
    # 2.5 s of amber/all-red (traffic.py applies the rule, vectorized).
    light_cycle: dict[tuple[int, int], float]
    light_offset: dict[tuple[int, int], float]
    light_split: dict[tuple[int, int], float]
    # per street: sorted u of its crossings and the crossing street ids
    cross_u: dict[int, np.ndarray] = field(default_factory=dict)
    cross_sid: dict[int, np.ndarray] = field(default_factory=dict)

    def street(self, sid: int) -> Street:
        return self.streets[sid]

    def key(self, a: int, b: int) -> tuple[int, int]:
        return (a, b) if self.streets[a].axis == 0 else (b, a)


def _crossing(a: Street, b: Street) -> tuple[float, float]:
    """Solve y = a.c(x), x = b.c(y) by fixed-point iteration (slopes are small)."""
    x = b.base
    y = a.base
    for _ in range(8):
        y = float(a.centre(x))
        x = float(b.centre(y))
    return x, y


def _street_bases(rng: np.random.Generator, half_extent: float) -> list[float]:
    """Centre-line offsets of one direction's streets: irregular blocks of 75-140 m from near 0 outwards."""
    pos = [float(rng.uniform(-30.0, 30.0))]
    while pos[-1] < half_extent:
        pos.append(pos[-1] + float(rng.uniform(75.0, 140.0)))
    p = pos[0]
    while p > -half_extent:
        p -= float(rng.uniform(75.0, 140.0))
        pos.insert(0, p)
    return pos


def _draw_streets(rng: np.random.Generator, half_extent: float) -> list[Street]:
    """Every street of the network, along x first, then along y, ids in that order."""
    streets: list[Street] = []
    for axis in (0, 1):
        # streets of one direction share a tilt (so they never cross each other inside the
        # network), up to ~9 degrees, different for the other direction: skewed intersections
        tilt = float(rng.uniform(-0.16, 0.16)) if rng.random() < 0.7 else 0.0
        for b in _street_bases(rng, half_extent):
            curvy = rng.random() < 0.4
            lanes = 2 if rng.random() < 0.45 else 1
            median = float(rng.uniform(1.5, 4.0)) if (lanes == 2 and rng.random() < 0.5) else 0.0
            streets.append(
                Street(
                    sid=len(streets),
                    axis=axis,
                    base=b,
                    amp=float(rng.uniform(3.0, 8.0)) if curvy else 0.0,
                    wavelength=float(rng.uniform(260.0, 520.0)),
                    phase=float(rng.uniform(0, 2 * np.pi)),
                    lanes=lanes,
                    median=median,
                    park_pos=bool(rng.random() < 0.55),
                    park_neg=bool(rng.random() < 0.55),
                    verge=float(rng.choice([0.0, 0.0, 1.0, 1.8])),
                    sidewalk=float(rng.uniform(2.0, 4.0)),
                    trees=bool(rng.random() < STREET_TREES),
                    tilt=tilt + float(rng.uniform(-0.02, 0.02)) if tilt else 0.0,
                )
            )
    return streets


def _index_crossings(net: Network) -> None:
    """Fill ``net.cross_u`` / ``net.cross_sid``: per street its crossings sorted along it, for route lookups."""
    streets = net.streets
    for s in streets:
        us, ids = [], []
        for other in streets:
            if other.axis == s.axis:
                continue
            x, y = net.crossings[net.key(s.sid, other.sid)]
            us.append(x if s.axis == 0 else y)
            ids.append(other.sid)
        order = np.argsort(us)
        net.cross_u[s.sid] = np.asarray(us)[order]
        net.cross_sid[s.sid] = np.asarray(ids)[order]


def make_network(rng: np.random.Generator, half_extent: float = 700.0) -> Network:
    """Draw a street grid covering [-half_extent, half_extent]^2 (the ego starts near the origin)."""
    streets = _draw_streets(rng, half_extent)
    crossings: dict[tuple[int, int], tuple[float, float]] = {}
    cycle: dict[tuple[int, int], float] = {}
    offset: dict[tuple[int, int], float] = {}
    split: dict[tuple[int, int], float] = {}
    along_x = [s for s in streets if s.axis == 0]
    along_y = [s for s in streets if s.axis == 1]
    for a in along_x:
        for b in along_y:
            k = (a.sid, b.sid)
            crossings[k] = _crossing(a, b)
            # every intersection is signalised: unsignalised crossings would need right-of-way
            # rules the IDM does not have (crossing traffic would drive through each other)
            cycle[k] = float(rng.uniform(22.0, 40.0))
            offset[k] = float(rng.uniform(0.0, cycle[k]))
            # the wider street gets the longer green
            split[k] = float(np.clip(0.5 + 0.13 * np.sign(a.lanes - b.lanes) + rng.uniform(-0.05, 0.05), 0.3, 0.7))
    net = Network(streets, crossings, cycle, offset, split)
    _index_crossings(net)
    return net


@dataclass
class Route:
    """A polyline at uniform arc-length step DS with per-point heading and curve speed limit."""

    xy: np.ndarray  # (P, 2) float64
    heading: np.ndarray  # (P,) rad
    vlimit: np.ndarray  # (P,) m/s, min of the curve limits over the next ~25 m
    stops: list[tuple[float, tuple[int, int], int]]  # (arc length of stop line, intersection key, axis)
    events: list[tuple[str, float]] = field(default_factory=list)  # ("left"/"right"/"lane_change", arc length)

    @property
    def length(self) -> float:
        return (len(self.xy) - 1) * DS


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _segment(st: Street, d: int, ua: float, ub: float, off_a: float, off_b: float, lc_start: float, lc_len: float) -> np.ndarray:
    """Dense points along ``st`` from ua to ub; the lateral offset blends off_a -> off_b over
    [lc_start, lc_start + lc_len] (a lane change), measured along the travel direction."""
    n = max(2, int(abs(ub - ua) / 0.25) + 1)
    u = np.linspace(ua, ub, n)
    w = _smoothstep((u - lc_start) * d / max(lc_len, 1e-6))
    off = off_a + (off_b - off_a) * w
    return st.to_world(u, st.centre(u) + off)


def _bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, n: int = 40) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2


def _finish(
    pts: list[np.ndarray], stop_marks: list[tuple[int, tuple[int, int], int]], event_marks: list[tuple[str, int]] | None = None,
    wobble: np.ndarray | None = None,
) -> Route:
    dense = np.concatenate(pts, 0)
    seg = np.hypot(*np.diff(dense, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-6])
    idx_map = np.cumsum(keep) - 1
    dense = dense[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
    s = np.arange(0.0, cum[-1], DS)
    xy = np.stack([np.interp(s, cum, dense[:, 0]), np.interp(s, cum, dense[:, 1])], -1)
    if len(xy) < 3:
        xy = np.concatenate([xy, xy[-1:] + [[DS, 0.0]], xy[-1:] + [[2 * DS, 0.0]]], 0)
    if wobble is not None:
        xy = xy + _lateral_wobble(xy, wobble)
    g = np.gradient(xy, axis=0)
    heading = np.arctan2(g[:, 1], g[:, 0])
    kappa = np.abs(np.gradient(np.unwrap(heading))) / DS
    vlim = np.sqrt(A_LAT / np.maximum(kappa, 1e-4))
    vlim = np.minimum(vlim, 30.0)
    # look ahead: the limit at a point is the min over the next 50 points (25 m)
    look = 50
    padded = np.concatenate([vlim, np.full(look, vlim[-1])])
    windows = np.lib.stride_tricks.sliding_window_view(padded, look + 1)[: len(vlim)]
    vlim_ahead = windows.min(axis=1)
    stops = [(float(cum[idx_map[i]]), key, axis) for i, key, axis in stop_marks]
    events = [(kind, float(cum[idx_map[min(i, len(idx_map) - 1)]])) for kind, i in (event_marks or [])]
    return Route(xy=xy, heading=heading, vlimit=vlim_ahead, stops=stops, events=events)


def _lateral_wobble(xy: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(P, 2) offsets across the path: drivers never hold a lane exactly, they drift and correct
    (two sinusoids, rows of ``w`` = (amplitude m, wavelength m, phase)), which gives the small
    steady yaw rates of real driving between the turns."""
    t = np.gradient(xy, axis=0)
    t /= np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]
    s = np.arange(len(xy)) * DS
    off = sum(a * np.sin(2 * np.pi * s / lam + ph) for a, lam, ph in w)
    return np.stack([-t[:, 1], t[:, 0]], -1) * off[:, None]


def _next_crossing(net: Network, st: Street, d: int, cur_u: float) -> tuple[float, Street, tuple[int, int]] | None:
    """The next intersection along ``st`` in direction ``d`` more than 14 m ahead of ``cur_u``:
    (its u on ``st``, the crossing street, the intersection key); None at the network's edge."""
    cu = net.cross_u[st.sid]
    ahead = np.nonzero((cu - cur_u) * d > 14.0)[0]
    if len(ahead) == 0:
        return None
    j = ahead[0] if d > 0 else ahead[-1]
    other = net.street(int(net.cross_sid[st.sid][j]))
    return float(cu[j]), other, net.key(st.sid, other.sid)


def _stop_and_entry(st: Street, other: Street, d: int, u_c: float, act: int) -> tuple[float, float]:
    """Where on ``st`` the stop line of the intersection at ``u_c`` is, and where a turn (``act`` != 0)
    leaves the lane for its arc (going straight the approach runs to the centre ``u_c``)."""
    half_other = max(other.edge(1), other.edge(-1))
    u_stop = u_c - d * (half_other + other.verge + 1.5)
    u_entry = u_c - d * (half_other + 2.0) if act != 0 else u_c
    return u_stop, u_entry


def _choose_turn(rng: np.random.Generator, heading: float, pos: np.ndarray, pull_radius: float, turn_p: float) -> int:
    """Draw what to do at an intersection at ``pos``: 0 straight, 1 left, -1 right.

    Beyond ``pull_radius`` from the origin the choices that head back toward it are weighted
    up (and those heading away down), so routes stay inside the rasterized window.
    """
    options = [(0, 1.0 - turn_p), (1, turn_p / 2), (-1, turn_p / 2)]  # 1 = left, -1 = right
    r = float(np.hypot(*pos))
    weights = []
    for act, w in options:
        nh = heading + act * np.pi / 2
        if r > pull_radius:
            toward = -(np.cos(nh) * pos[0] + np.sin(nh) * pos[1]) / r
            w *= 5.0 if toward > 0.3 else (0.15 if toward < -0.3 else 1.0)
        weights.append(w)
    wts = np.asarray(weights) / sum(weights)
    return options[int(rng.choice(3, p=wts))][0]


def _target_lane(rng: np.random.Generator, st: Street, act: int, lane: int, lane_change_p: float) -> int:
    """The lane to be in at the intersection: right turns leave from the outer lane, left turns
    from the inner one; going straight on a 2-lane street sometimes changes lanes."""
    if act == 0:
        if st.lanes > 1 and rng.random() < lane_change_p:
            return 1 - lane
        return lane
    return st.lanes - 1 if act == -1 else 0


def _approach(
    rng: np.random.Generator, st: Street, d: int, cur_u: float, u_entry: float, lane: int, off: float, tgt: int,
) -> tuple[np.ndarray, int, float, int | None]:
    """Dense points from ``cur_u`` to ``u_entry`` along ``st``, changing to lane ``tgt`` on the way
    when the stretch is long enough (``LC_LEN[0] + LC_MARGIN``, 26 m) for a lane change.

    Returns (points, lane, lateral offset at the end, index of the lane change's middle point
    within the points or None when there was none).
    """
    seg_len = abs(u_entry - cur_u)
    new_off = st.lane_offset(d, tgt)
    if tgt != lane and seg_len > LC_LEN[0] + LC_MARGIN:
        lc_len = float(rng.uniform(LC_LEN[0], min(LC_LEN[1], seg_len - LC_MARGIN)))
        lc_start = cur_u + d * float(rng.uniform(3.0, max(3.5, seg_len - lc_len - LC_MARGIN + 3.0)))
        seg = _segment(st, d, cur_u, u_entry, off, new_off, lc_start, lc_len)
        us_ = np.linspace(cur_u, u_entry, len(seg))
        return seg, tgt, new_off, int(np.argmin(np.abs(us_ - lc_start)))
    return _segment(st, d, cur_u, u_entry, off, off, 0.0, 1.0), lane, off, None


def _stop_index(cur_u: float, u_entry: float, u_stop: float, d: int, n: int) -> int | None:
    """Index of the stop line among the ``n`` approach points from ``cur_u`` to ``u_entry``: the point
    closest to ``u_stop``; None when the stop line is not ahead of ``cur_u`` (already passed)."""
    if (u_stop - cur_u) * d > 0:
        return int(np.argmin(np.abs(np.linspace(cur_u, u_entry, n) - u_stop)))
    return None


def _turn_arc(
    st: Street, other: Street, d: int, act: int, off: float, crossing: tuple[float, float], p0: np.ndarray,
) -> tuple[np.ndarray, int, int, float, float]:
    """The curve from ``p0`` (the entry into the intersection) onto ``other``'s target lane.

    Returns (arc points, new direction, new lane, u where the arc leaves the intersection, new
    lateral offset). The arc is a quadratic Bezier whose control point is where the incoming lane
    line meets the outgoing one.
    """
    cx, cy = crossing
    nd = (d if act == 1 else -d) if st.axis == 0 else (-d if act == 1 else d)
    nlane = other.lanes - 1 if act == -1 else 0
    u_c_other = cy if other.axis == 1 else cx
    half_this = max(st.edge(1), st.edge(-1))
    u_exit = u_c_other + nd * (half_this + 2.0)
    n_off = other.lane_offset(nd, nlane)
    p2 = other.to_world(np.array([u_exit]), other.centre(np.array([u_exit])) + n_off)[0]
    # control point: where the incoming lane line meets the outgoing lane line
    u_ctrl = float(other.centre(u_c_other)) + n_off  # the outgoing lane's cross coordinate
    p1 = st.to_world(np.array([u_ctrl]), st.centre(np.array([u_ctrl])) + off)[0]
    return _bezier(p0, p1, p2), nd, nlane, u_exit, n_off


def build_route(
    net: Network,
    rng: np.random.Generator,
    sid: int,
    d: int,
    lane: int,
    u0: float,
    length: float,
    pull_radius: float = 130.0,
    lane_change_p: float = 0.3,
    turn_p: float = 0.45,
    wobble: float = 0.25,
) -> Route:
    """A vehicle route from (street sid, direction d, lane, u0) of at least ``length`` metres.

    At every intersection the vehicle goes straight or turns (right turns end in the outer lane,
    left turns in the inner one); on 2-lane streets it changes lanes now and then (and before a
    turn when it is in the wrong lane). Beyond ``pull_radius`` from the origin, turns that head
    back toward the origin are preferred, so routes stay inside the rasterized window. The driver
    drifts across the lane by up to about ``wobble`` metres (:func:`_lateral_wobble`).
    """
    st = net.street(sid)
    pts: list[np.ndarray] = []
    marks: list[tuple[int, tuple[int, int], int]] = []
    events: list[tuple[str, int]] = []
    npts = 0
    total = 0.0
    cur_u = u0
    off = st.lane_offset(d, lane)
    while total < length:
        nxt = _next_crossing(net, st, d, cur_u)
        if nxt is None:  # edge of the network: run straight out
            end = cur_u + d * (length - total + 10)
            pts.append(_segment(st, d, cur_u, end, off, off, 0.0, 1.0))
            break
        u_c, other, key = nxt
        cx, cy = net.crossings[key]
        act = _choose_turn(rng, st.heading(d), np.array([cx, cy]), pull_radius, turn_p)
        u_stop, u_entry = _stop_and_entry(st, other, d, u_c, act)
        tgt = _target_lane(rng, st, act, lane, lane_change_p)
        seg, lane, off, lc_at = _approach(rng, st, d, cur_u, u_entry, lane, off, tgt)
        if lc_at is not None:
            events.append(("lane_change", npts + lc_at))
        stop_at = _stop_index(cur_u, u_entry, u_stop, d, len(seg))
        if stop_at is not None:
            marks.append((npts + stop_at, key, st.axis))
        pts.append(seg)
        npts += len(seg)
        total += abs(u_entry - cur_u)
        if act == 0:
            cur_u = u_entry
            continue
        arc, nd, nlane, u_exit, n_off = _turn_arc(st, other, d, act, off, (cx, cy), seg[-1])
        events.append(("left" if act == 1 else "right", npts))
        pts.append(arc[1:])
        npts += len(arc) - 1
        total += float(np.hypot(*np.diff(arc, axis=0).T).sum())
        st, d, lane, cur_u, off = other, nd, nlane, u_exit, n_off
    w = np.stack([rng.uniform(0.4, 1.0, 2) * wobble / 2, rng.uniform(20.0, 50.0, 2), rng.uniform(0, 2 * np.pi, 2)], -1)
    return _finish(pts, marks, events, w)


def sidewalk_route(st: Street, side: int, frac: float, d: int, u0: float, length: float) -> Route:
    """A straight walk along a sidewalk (crossing side streets on their crosswalks)."""
    off = side * (st.edge(side) + st.verge + frac * st.sidewalk)
    seg = _segment(st, d, u0, u0 + d * length, off, off, 0.0, 1.0)
    return _finish([seg], [])
