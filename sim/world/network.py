"""Road networks: build SUMO nets from the scenario, or load given ones, and the road frame along them.

Kinds (RoadConfig.kind):
- `straight`: one edge `ref` of `length_m` (and `rev` back when bidirectional), z from `grade_pct` at the
  nodes. Traffic enters at the start of `ref`.
- `arc`: a straight approach `approach`, the arc `ref` (radius_m, angle_deg, turning left), a straight
  `exit`, each straight `approach_m` long; reverse edges `rev_exit`, `rev`, `rev_approach` when bidirectional.
- `s_curve`: as `arc`, but `ref` is a left bend then a right bend of the same radius and angle.
- `net`: any `.net.xml` (relative to the scenario, or "sumo:..."), reference edge by id.
- `opendrive`: a `.xodr` converted with netconvert, then as `net`.

Built nets write SUMO plain XML (`.nod.xml` with z, `.edg.xml` with 3D shapes, numLanes, width, speed)
and run netconvert with `--offset.disable-normalization`, so `world` (SUMO network coordinates) equals
the builder's coordinates: the reference edge starts at the origin heading +x. Grades apply along the
whole chain, as a vertical profile of the built line (z = grade · distance along it; lanes spread to its
right, so on a bend a lane at radius R + d has slope grade · R / (R + d)); a vertical curve
(`grade_end_pct`, `vertical_curve_m`) is a parabola in that profile, centred on the mount station, with
shape points every PROFILE_STEP_M. The cross-section (crossfall, banking) is not SUMO's: `Network.section`
(sim/world/section.py) carries it for the scene, the vehicles and the truth. Built and converted nets are
cached under `$ROADCAL_CACHE/nets` (default `~/.cache/roadcal/nets`) by a hash of the netconvert input
and version.

Station: the 3D distance along the reference lane's shape from its start (SUMO's lane position, as
netconvert sets a lane's length to its 3D shape length). It never runs across edges.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import xml.sax
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.config import Scenario, resolve_path
from sim.errors import ScenarioError
from sim.world.section import Bend, CrossSection, VerticalProfile, resample_xy
from sim.world.types import RoadFrame

ARC_STEP_DEG = 0.25  # shape point spacing on arcs: the chord's tangent error is at most half of it
NETCONVERT_BUILD_OPTIONS = ("--offset.disable-normalization", "true", "--no-turnarounds", "true",
                            "--geometry.min-dist", "0.001", "--precision", "4")
_BUILDER_VERSION = "1"  # bump when the plain XML a builder writes changes meaning
PROFILE_STEP_M = 1.0  # shape point spacing along a road with a vertical curve (parabola chord error < 0.1 mm)
BLEND_M = 5.0  # [m] the road-frame tangent blends two segment directions only this close to their vertex


@dataclass(frozen=True, eq=False)
class Network:
    """A SUMO network and the reference lane that defines the station and the road frame.

    net_path       : the .net.xml (built, converted or given)
    reference_edge : edge id whose lane `reference_lane` defines the station and road frame
    reference_lane : lane id, e.g. "ref_0"
    reverse_edge   : the opposite-direction edge (same nodes, swapped), None if there is none
    offset_world   : (3,) float64, SUMO's netOffset (network = projected input + offset), metres. Every
                     position here and elsewhere is in `world` = SUMO network coordinates; the offset only
                     relates them to the source's projection (OSM/UTM). Zero for built nets.
    forward_route  : edge ids a flow in the reference direction follows (approach, reference edge, exit)
    reverse_route  : edge ids of the opposite direction's flow, () if none
    lead_in_m      : length of forward_route before the reference edge starts, metres
    lane_shape_world : (m, 3) float64, the reference lane's polyline (world, metres)
    section        : the built road's cross-section and profile (sim/world/section.py); None for nets
                     given or converted (their lanes' z is the surface)
    movements      : intersections: (in edge, out edge, turn) for every movement through the junction,
                     turn = "straight" | "left" | "right"; () otherwise
    """

    net_path: Path
    reference_edge: str
    reference_lane: str
    reverse_edge: str | None
    offset_world: np.ndarray
    forward_route: tuple[str, ...]
    reverse_route: tuple[str, ...]
    lead_in_m: float
    speed_limit_mps: float  # of the reference lane
    lane_shape_world: np.ndarray = dataclasses.field(repr=False)
    section: CrossSection | None = dataclasses.field(default=None, repr=False)
    movements: tuple[tuple[str, str, str], ...] = ()

    @property
    def reference_length_m(self) -> float:
        """3D length of the reference lane, metres (the largest valid station)."""
        return float(_cumulative_length(self.lane_shape_world)[-1])

    def lane_shape_3d(self) -> np.ndarray:
        """(m, 3) float64 copy of the reference lane polyline, world frame, metres."""
        return self.lane_shape_world.copy()

    def road_frame(self, station_m: float) -> RoadFrame:
        """The road frame at `station_m` (metres along the reference lane, 3D).

        origin: the lane-centre point, interpolated within the shape segment containing the station;
        X: the unit tangent (with grade): the direction of the segment containing the station, blended
        linearly with the next or previous one within BLEND_M of a vertex (see below); Z: the surface normal, up (no cross-slope:
        Z = normalize(up − (up·X) X)); Y = Z × X, to the left of travel.
        Where the built road has a cross slope (crossfall, banking; SUMO's lane z is its edge's), the lane
        lies on the section's surface: the origin drops onto it, X gains the rate at which the lane's height
        above SUMO's changes (banking run-in) and Z is the surface normal there, made perpendicular to X.
        """
        shape = self.lane_shape_world
        s = _cumulative_length(shape)
        if not 0.0 <= station_m <= s[-1] + 1e-9:
            raise ScenarioError(f"station_m = {station_m:g} is outside the reference lane "
                                f"'{self.reference_lane}'; expected [0, {s[-1]:.2f}]")
        # segment i spans [s[i], s[i+1]]; a station on a vertex takes the following segment
        i = int(np.clip(np.searchsorted(s, station_m, side="right") - 1, 0, len(s) - 2))
        seg = np.diff(shape, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        origin = shape[i] + seg[i] * ((station_m - s[i]) / seg_len[i])
        directions = seg / seg_len[:, None]
        x = directions[i]
        # around a vertex k, blend the two segment directions linearly from h_prev before it to h_next
        # after it, each min(BLEND_M, half its segment): a polyline sampled from an arc (metre-long
        # segments) gives the arc's tangent (the blend runs midpoint to midpoint), not a chord that jumps
        # at every vertex, while a long straight segment of an OSM net keeps its own direction up to
        # BLEND_M from its ends
        k = int(np.argmin(np.abs(s[1:-1] - station_m))) + 1 if len(s) > 2 else 0
        if k:
            h_prev, h_next = min(BLEND_M, seg_len[k - 1] / 2.0), min(BLEND_M, seg_len[k] / 2.0)
            if s[k] - h_prev <= station_m <= s[k] + h_next:
                w = (station_m - (s[k] - h_prev)) / (h_prev + h_next)
                x = (1.0 - w) * directions[k - 1] + w * directions[k]
        # before the middle of a lane's first segment or after the middle of its last one, a sampled curve
        # (both end segments shorter than 2 BLEND_M) continues the midpoint-to-midpoint blend outwards: the
        # chord of the first segment of an arc is half a segment's turn off its tangent at the lane's start
        # (0.125 deg on a bend sampled every 0.25 deg); long OSM segments keep their own direction
        for end, a, b in ((0, 0, 1), (-1, -1, -2)):
            if len(seg_len) >= 2 and max(seg_len[a], seg_len[b]) <= 2.0 * BLEND_M:
                beyond = (seg_len[a] / 2.0 - station_m) if end == 0 else (station_m - (s[-1] - seg_len[a] / 2.0))
                if beyond > 0.0:
                    x = directions[a] + (directions[a] - directions[b]) * beyond / ((seg_len[a] + seg_len[b]) / 2.0)
        x = x / np.linalg.norm(x)
        up = np.array([0.0, 0.0, 1.0])
        if self.section is not None and self.section.has_cross_slope:
            origin, x, up = self._on_surface(s, station_m, origin, x)
        z = up - (up @ x) * x
        z /= np.linalg.norm(z)
        y = np.cross(z, x)
        return RoadFrame(origin_world=origin, R_world_road=np.column_stack([x, y, z]))

    def _on_surface(self, s: np.ndarray, station_m: float, origin: np.ndarray, x_lane: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The lane-centre point on the section's surface, the surface lane's unit tangent, and the surface
        normal there (see road_frame)."""
        h = 0.5  # metres: the lift above SUMO's lane is linear in s over the run-in, so the difference is exact
        stations = np.clip(np.array([station_m - h, station_m, station_m + h]), 0.0, s[-1])
        pts = np.stack([_point_at(self.lane_shape_world, s, st) for st in stations])
        lift = self.section.surface_z(pts[:, :2]) - pts[:, 2]  # surface height above SUMO's lane
        x = x_lane + (lift[2] - lift[0]) / (stations[2] - stations[0]) * np.array([0.0, 0.0, 1.0])
        origin = origin + np.array([0.0, 0.0, self.section.surface_z(origin[None, :2])[0] - origin[2]])
        return origin, x / np.linalg.norm(x), self.section.surface_normal(origin[None, :2])[0]


def _point_at(shape: np.ndarray, s: np.ndarray, station_m: float) -> np.ndarray:
    """(3,) the point `station_m` along an (m, 3) polyline whose cumulative lengths are s (m,)."""
    i = int(np.clip(np.searchsorted(s, station_m, side="right") - 1, 0, len(s) - 2))
    return shape[i] + (shape[i + 1] - shape[i]) * ((station_m - s[i]) / (s[i + 1] - s[i]))


def _cumulative_length(shape: np.ndarray) -> np.ndarray:
    """(m,) float64 3D arc length at each vertex of an (m, 3) polyline."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(shape, axis=0), axis=1))])


# ---- netconvert -----------------------------------------------------------------------------------

def netconvert_binary() -> str:
    """Path of netconvert: the eclipse-sumo wheel's, else the one on PATH."""
    try:
        import sumo

        candidate = Path(sumo.SUMO_HOME) / "bin" / "netconvert"
        if candidate.exists():
            return str(candidate)
    except ImportError:
        pass
    found = shutil.which("netconvert")
    if not found:
        raise ScenarioError("netconvert not found; install it with: pip install eclipse-sumo")
    return found


@functools.lru_cache(maxsize=1)
def netconvert_version() -> str:
    """The first line of `netconvert --version` (part of the cache key)."""
    out = subprocess.run([netconvert_binary(), "--version"], capture_output=True, text=True, check=False)
    return out.stdout.splitlines()[0].strip() if out.stdout else "unknown"


def _run_netconvert(args: list[str], what: str) -> None:
    """Run netconvert quietly; on failure raise ScenarioError with netconvert's own first error line."""
    proc = subprocess.run([netconvert_binary(), *args], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        lines = [ln.strip() for ln in (proc.stderr + "\n" + proc.stdout).splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.startswith("Error")] or lines or [f"exit code {proc.returncode}"]
        raise ScenarioError(f"netconvert failed on {what}: {errors[0]}")


def default_cache_dir() -> Path:
    root = os.environ.get("ROADCAL_CACHE")
    return Path(root) / "nets" if root else Path.home() / ".cache" / "roadcal" / "nets"


def _cached_netconvert(inputs: dict[str, bytes], options: list[str], stem: str, cache_dir: Path,
                       what: str) -> Path:
    """Convert `inputs` (file name → content, written beside the net) with netconvert, cached.

    The key hashes the inputs, the options and netconvert's version; a hit runs nothing. Writes go to a
    temporary name first so concurrent builds never see half a file.
    """
    h = hashlib.sha256()
    for name in sorted(inputs):
        h.update(name.encode() + b"\0" + inputs[name] + b"\0")
    h.update("\0".join(options).encode() + b"\0" + netconvert_version().encode() + _BUILDER_VERSION.encode())
    key = h.hexdigest()[:20]
    net_path = cache_dir / f"{stem}-{key}.net.xml"
    if net_path.exists():
        return net_path
    cache_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache_dir, prefix=".build-") as tmp:
        tmp_dir = Path(tmp)
        args: list[str] = []
        for name, content in inputs.items():
            (tmp_dir / name).write_bytes(content)
            shutil.copyfile(tmp_dir / name, cache_dir / f"{stem}-{key}.{name}")  # kept for inspection
        for opt in options:  # input names in options refer to files in tmp_dir
            args.append(str(tmp_dir / opt) if opt in inputs else opt)
        out = tmp_dir / "out.net.xml"
        _run_netconvert([*args, "-o", str(out), "--no-warnings", "true"], what)
        os.replace(out, net_path)
    return net_path


# ---- builders: plain XML --------------------------------------------------------------------------

def _straight_points(p0: np.ndarray, heading_rad: float, length_m: float) -> np.ndarray:
    """(2, 2) xy end points of a straight."""
    d = np.array([np.cos(heading_rad), np.sin(heading_rad)])
    return np.stack([p0, p0 + length_m * d])


def _arc_points(p0: np.ndarray, heading_rad: float, radius_m: float, angle_deg: float,
                turn: int) -> np.ndarray:
    """(k, 2) xy points of a circular arc from p0 (heading `heading_rad`), turning left (+1) or right
    (−1) by `angle_deg`, one point every ARC_STEP_DEG or finer."""
    n = max(2, int(np.ceil(angle_deg / ARC_STEP_DEG)) + 1)
    centre = p0 + turn * radius_m * np.array([-np.sin(heading_rad), np.cos(heading_rad)])
    h = heading_rad + turn * np.radians(np.linspace(0.0, angle_deg, n))
    return centre + turn * radius_m * np.stack([np.sin(h), -np.cos(h)], axis=1)


def _centre_pieces(road) -> list[tuple[str, np.ndarray]]:
    """The forward chain as (edge id, (k, 2) xy polyline) pieces, starting at the origin heading +x for
    the reference edge (the approach lies before it, at negative x)."""
    return _chain(road)[0]


def _chain(road) -> tuple[list[tuple[str, np.ndarray]], tuple[Bend, ...]]:
    """The forward chain's pieces (see _centre_pieces) and its bends, in s along the chain from its start."""
    origin = np.zeros(2)
    if road.kind == "straight":
        return [("ref", _straight_points(origin, 0.0, road.length_m))], ()
    a = road.approach_m
    bend_m = road.radius_m * np.radians(road.angle_deg)
    if road.kind == "arc":
        ref = _arc_points(origin, 0.0, road.radius_m, road.angle_deg, +1)
        end_heading = np.radians(road.angle_deg)
        bends = (Bend(a, a + bend_m, +1),)
    else:  # s_curve: left bend, then a right bend back to the initial heading
        first = _arc_points(origin, 0.0, road.radius_m, road.angle_deg, +1)
        second = _arc_points(first[-1], np.radians(road.angle_deg), road.radius_m, road.angle_deg, -1)
        ref = np.concatenate([first, second[1:]])
        end_heading = 0.0
        bends = (Bend(a, a + bend_m, +1), Bend(a + bend_m, a + 2 * bend_m, -1))
    pieces = [("ref", ref)]
    if road.approach_m > 0:
        pieces.insert(0, ("approach", _straight_points(np.array([-road.approach_m, 0.0]), 0.0,
                                                      road.approach_m)))
        pieces.append(("exit", _straight_points(ref[-1], end_heading, road.approach_m)))
    return pieces, bends


def cross_section(road, curve_centre_m: float = 0.0) -> CrossSection:
    """The cross-section and vertical profile of a built road (sim/world/section.py); the vertical curve,
    if any, centred on `curve_centre_m` along the chain."""
    pieces, bends = _chain(road)
    line = np.concatenate([pieces[0][1]] + [xy[1:] for _, xy in pieces[1:]])
    profile = VerticalProfile(road.grade_pct / 100.0, road.grade_end_pct / 100.0,
                              curve_centre_m - road.vertical_curve_m / 2, road.vertical_curve_m)
    return CrossSection(line, profile, road.crossfall_pct / 100.0, road.superelevation_pct / 100.0,
                        road.runoff_m, bends, road.bidirectional)


def plain_xml(scenario: Scenario, curve_centre_m: float = 0.0) -> tuple[str, str]:
    """(nodes XML, edges XML) of a built road kind (straight | arc | s_curve); a vertical curve, if any,
    centred on `curve_centre_m` along the chain."""
    road = scenario.road
    pieces = _centre_pieces(road)
    profile = cross_section(road, curve_centre_m).profile
    # z from the vertical profile along the centre line, from the start of the chain
    s0 = 0.0
    pieces_3d: list[tuple[str, np.ndarray]] = []
    for edge_id, xy in pieces:
        if road.vertical_curve_m > 0:  # shape points close enough to follow the parabola
            xy = resample_xy(xy, PROFILE_STEP_M)
        s = s0 + np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        pieces_3d.append((edge_id, np.column_stack([xy, profile.z_m(s)])))
        s0 = s[-1]
    zd = 6 if road.vertical_curve_m > 0 else 4  # z digits: see _build_road
    node_pts = [pieces_3d[0][1][0]] + [pts[-1] for _, pts in pieces_3d]
    nodes = ["<nodes>"] + [
        f'    <node id="n{i}" x="{p[0]:.4f}" y="{p[1]:.4f}" z="{p[2]:.{zd}f}" type="priority"/>'
        for i, p in enumerate(node_pts)] + ["</nodes>"]

    def shape(pts: np.ndarray) -> str:
        return " ".join(f"{x:.4f},{y:.4f},{z:.{zd}f}" for x, y, z in pts)

    lane_attrs = f'numLanes="{road.lanes}" width="{road.lane_width_m:g}" speed="{road.speed_limit_mps:g}"'
    edges = ["<edges>"]
    for i, (edge_id, pts) in enumerate(pieces_3d):
        edges.append(f'    <edge id="{edge_id}" from="n{i}" to="n{i + 1}" {lane_attrs} '
                     f'shape="{shape(pts)}"/>')
        if road.bidirectional:
            rev_id = "rev" if edge_id == "ref" else f"rev_{edge_id}"
            edges.append(f'    <edge id="{rev_id}" from="n{i + 1}" to="n{i}" {lane_attrs} '
                         f'shape="{shape(pts[::-1])}"/>')
    edges.append("</edges>")
    return "\n".join(nodes) + "\n", "\n".join(edges) + "\n"


# arm k of an intersection points this way from the centre (degrees, counter-clockwise from east):
# W, S, E, N; a 3-arm junction (a tee) drops N, so its stem is S and W-E is the through road
ARM_DIRECTIONS_DEG = {4: (180.0, 270.0, 0.0, 90.0), 3: (180.0, 270.0, 0.0)}


def intersection_xml(scenario: Scenario) -> tuple[str, str, tuple[tuple[str, str, str], ...]]:
    """(nodes XML, edges XML, movements) of a 3- or 4-arm junction: the centre `c` at (arm_length_m, 0),
    arm k's end node at arm_length_m from it along ARM_DIRECTIONS_DEG[arms][k], two-way arms `arm{k}_in`
    (towards the centre) and `arm{k}_out`, each `lanes` wide. Arm 0's inbound edge starts at the origin
    heading +x (the reference edge). W-E (arms 0 and 2) is the major road of a priority junction; a
    traffic-light junction gets netconvert's default programme. Movements: from every inbound arm to every
    other arm, classified by the turn angle (no U-turns)."""
    road = scenario.road
    L = road.arm_length_m
    centre = np.array([L, 0.0])
    dirs = ARM_DIRECTIONS_DEG[road.arms]
    ends = [centre + L * np.array([np.cos(np.radians(a)), np.sin(np.radians(a))]) for a in dirs]
    nodes = ["<nodes>", f'    <node id="c" x="{centre[0]:.4f}" y="{centre[1]:.4f}" z="0.0000" type="{road.junction}"/>']
    nodes += [f'    <node id="a{k}" x="{p[0]:.4f}" y="{p[1]:.4f}" z="0.0000" type="priority"/>'
              for k, p in enumerate(ends)]
    nodes.append("</nodes>")
    lane_attrs = f'numLanes="{road.lanes}" width="{road.lane_width_m:g}" speed="{road.speed_limit_mps:g}"'
    edges = ["<edges>"]
    for k in range(road.arms):
        priority = 2 if k in (0, 2) else 1
        edges.append(f'    <edge id="arm{k}_in" from="a{k}" to="c" priority="{priority}" {lane_attrs}/>')
        edges.append(f'    <edge id="arm{k}_out" from="c" to="a{k}" priority="{priority}" {lane_attrs}/>')
    edges.append("</edges>")
    movements = []
    names = {0: "straight", 90: "left", -90: "right"}
    for i, a_in in enumerate(dirs):
        for j, a_out in enumerate(dirs):
            turn = round((a_out - (a_in + 180.0) + 180.0) % 360.0 - 180.0)  # travel in → travel out
            if i != j and turn in names:
                movements.append((f"arm{i}_in", f"arm{j}_out", names[turn]))
    return "\n".join(nodes) + "\n", "\n".join(edges) + "\n", tuple(movements)


# ---- loading --------------------------------------------------------------------------------------

def _is_reverse(a, b) -> bool:
    """Whether edges a and b join the same two nodes in opposite directions."""
    return a.getFromNode() is b.getToNode() and a.getToNode() is b.getFromNode()


def _route_chain(net, ref, lead_m: float) -> tuple[tuple[str, ...], float]:
    """Edge ids from upstream of `ref` (at least `lead_m` before it, where the net allows) through `ref`
    and downstream of it (up to `lead_m`), following the widest connected edge; and the upstream length."""
    def widest(current, edges, seen):
        # skip turnarounds (the edge back over the same nodes) and loops
        edges = [e for e in edges if e.getFunction() != "internal" and e.allows("passenger")
                 and e.getID() not in seen and not _is_reverse(e, current)]
        return max(edges, key=lambda e: (e.getLaneNumber(), e.getLength()), default=None)

    seen = {ref.getID()}
    up: list = []
    lead = 0.0
    edge = ref
    while lead < lead_m and (edge := widest(edge, edge.getIncoming(), seen)) is not None:
        up.insert(0, edge)
        seen.add(edge.getID())
        lead += edge.getLength()
    down: list = []
    run = 0.0
    edge = ref
    while run < lead_m and (edge := widest(edge, edge.getOutgoing(), seen)) is not None:
        down.append(edge)
        seen.add(edge.getID())
        run += edge.getLength()
    return tuple(e.getID() for e in [*up, ref, *down]), lead


def load_network(net_path: Path, reference_edge: str, reference_lane: int, lead_m: float,
                 source: str | None = None) -> Network:
    """Read a .net.xml and pick the reference lane; flows' routes follow the reference edge's chain.
    `source` names the file the user gave, in messages (default: net_path)."""
    import sumolib

    source = source or str(net_path)
    if not net_path.is_file():
        raise ScenarioError(f"road.path: network file not found: {net_path}")
    try:
        net = sumolib.net.readNet(str(net_path), withInternal=False)
    except (xml.sax.SAXException, OSError) as exc:
        raise ScenarioError(f"road.path: cannot read network {source}: {str(exc).splitlines()[0]}") from None
    except (KeyError, ValueError, TypeError, AttributeError, IndexError) as exc:  # well-formed XML, not a net
        raise ScenarioError(f"road.path: cannot read network {source}: not a SUMO network "
                            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not net.hasEdge(reference_edge):
        ids = sorted(e.getID() for e in net.getEdges())
        close = difflib.get_close_matches(reference_edge, ids, n=3)
        shown = close or ids[:8]
        raise ScenarioError(f"road.reference_edge = '{reference_edge}' is not an edge of {source}; "
                            f"{'close' if close else 'some'} edge ids: {', '.join(shown)}")
    ref = net.getEdge(reference_edge)
    if reference_lane >= ref.getLaneNumber():
        raise ScenarioError(f"road.reference_lane = {reference_lane} is not allowed; edge '{reference_edge}' "
                            f"has lanes 0..{ref.getLaneNumber() - 1}")
    lane = ref.getLane(reference_lane)
    reverse = next((e for e in ref.getToNode().getOutgoing()
                    if _is_reverse(e, ref) and e.getFunction() != "internal"), None)
    forward_route, lead_in = _route_chain(net, ref, lead_m)
    reverse_route = _route_chain(net, reverse, lead_m)[0] if reverse is not None else ()
    offset = np.array([*net.getLocationOffset(), 0.0], dtype=np.float64)
    return Network(net_path=net_path, reference_edge=reference_edge, reference_lane=lane.getID(),
                   reverse_edge=reverse.getID() if reverse is not None else None, offset_world=offset,
                   forward_route=forward_route, reverse_route=reverse_route, lead_in_m=float(lead_in),
                   speed_limit_mps=float(lane.getSpeed()),
                   lane_shape_world=np.asarray(lane.getShape3D(), dtype=np.float64))


def _build_road(scenario: Scenario, cache_dir: Path) -> Network:
    """A built road kind. A vertical curve is centred on the mount station (or `vertical_curve_offset_m`
    past it): a station is 3-D length along the reference lane, which the curve itself changes, so the
    centre is found by fixed-point iteration (the horizontal geometry does not move; two or three builds,
    each cached). A centre off the reference lane continues along the line from the lane's end."""
    road = scenario.road
    at_station_m = scenario.mount.station_m + road.vertical_curve_offset_m
    centre_m = (road.approach_m if road.kind != "straight" else 0.0) + at_station_m
    options = list(NETCONVERT_BUILD_OPTIONS)
    if road.vertical_curve_m > 0:  # z to the micrometre: 0.1 mm over 1 m shape steps wobbles a tangent by 1e-4
        options[options.index("--precision") + 1] = "6"
    for _ in range(6):
        nodes, edges = plain_xml(scenario, centre_m)
        net_path = _cached_netconvert(
            {"road.nod.xml": nodes.encode(), "road.edg.xml": edges.encode()},
            ["--node-files", "road.nod.xml", "--edge-files", "road.edg.xml", *options],
            road.kind, cache_dir, f"the {road.kind} road built from {scenario.source or 'the scenario'}")
        network = load_network(net_path, "ref", road.reference_lane, road.approach_m)
        section = cross_section(road, centre_m)
        if road.vertical_curve_m <= 0:
            break
        shape = network.lane_shape_world
        s = _cumulative_length(shape)
        on_lane_m = float(np.clip(at_station_m, 0.0, s[-1]))
        at_m = float(section.locate(_point_at(shape, s, on_lane_m)[None, :2])[0][0]) + (at_station_m - on_lane_m)
        if abs(at_m - centre_m) < 1e-3:
            break
        centre_m = at_m
    return dataclasses.replace(network, section=section)


def build_network(scenario: Scenario, cache_dir: Path | None = None) -> Network:
    """The scenario's network: built (straight | arc | s_curve), converted (opendrive) or loaded (net)."""
    road = scenario.road
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    if road.kind in ("straight", "arc", "s_curve"):
        return _build_road(scenario, cache_dir)
    if road.kind == "intersection":
        nodes, edges, movements = intersection_xml(scenario)
        net_path = _cached_netconvert(
            {"road.nod.xml": nodes.encode(), "road.edg.xml": edges.encode()},
            ["--node-files", "road.nod.xml", "--edge-files", "road.edg.xml", *NETCONVERT_BUILD_OPTIONS],
            "intersection", cache_dir, f"the intersection built from {scenario.source or 'the scenario'}")
        network = load_network(net_path, "arm0_in", road.reference_lane, road.arm_length_m)
        return dataclasses.replace(network, movements=movements)
    path = resolve_path(scenario, road.path)
    if road.kind == "opendrive":
        if not path.is_file():
            raise ScenarioError(f"road.path: OpenDRIVE file not found: {path}")
        net_path = _cached_netconvert({"road.xodr": path.read_bytes()},
                                      ["--opendrive-files", "road.xodr", "--precision", "4"],
                                      "opendrive", cache_dir, str(path))
        return load_network(net_path, road.reference_edge, road.reference_lane, road.approach_m, str(path))
    return load_network(path, road.reference_edge, road.reference_lane, road.approach_m)
