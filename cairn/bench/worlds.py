"""Six exact-truth worlds of the building types Cairn must map: their plans, lasers and drives.

Each world is fixed (the same geometry for every seed; seeds vary only the sensor and odometry
noise) and carries the laser a robot there would have. Every world has a drive that revisits
places (loops can close) and one that does not.

==========  ===========  ==========================================================  =============================
world       size (m)     what makes it hard                                          laser
==========  ===========  ==========================================================  =============================
office      48 x 30      rooms off a ring corridor, a cross corridor (two loops),     270°, 271 beams, 30 m
                         glass meeting-room walls and a glass lab front
hall        60 x 40      open: walls mostly 15-40 m away, 15 identical pillars,       270°, 271 beams, 50 m
                         a glass façade with mullions
corridor    300 x 2.2    one straight corridor, recessed doors, three side rooms,     270°, 271 beams, 30 m
                         a dead-end branch, a glass lab wall
campus      150 x 100    outdoors: sparse building walls, trees and lamp posts        360°, 360 beams, 80 m
                         (circles), hedges, glass fronts, foliage returns
warehouse   52 x 40      eight rows of racks, identical bays (strong aliasing),       270°, 271 beams, 30 m
                         uprights, empty bays that see through
home        11 x 8       small rooms, furniture, chair and table legs, a glass door   360°, 360 beams, 12 m
==========  ===========  ==========================================================  =============================

    run = simulate_drive(get_world("hall"), "sweep", "medium", seed=1)   # cairn.bench.world_sim
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from cairn.bench.world_geometry import Geometry
from cairn.bench.world_sim import Drive, LaserSpec, Motion, World, WorldError

DEG = math.pi / 180.0


# -- building blocks ------------------------------------------------------------------

def rect(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    """The four sides of an axis-aligned rectangle."""
    return [[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]]


def wall(a, b, gaps=()) -> list[list[float]]:
    """Segments of the wall a→b with gaps (offset of the gap's centre from a, width), m."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    length = float(np.hypot(*(b - a)))
    u = (b - a) / length
    cuts = [0.0]
    for centre, width in sorted(gaps):
        cuts += [centre - width / 2, centre + width / 2]
    cuts.append(length)
    return [[*(a + u * s), *(a + u * e)] for s, e in zip(cuts[::2], cuts[1::2]) if e - s > 1e-6]


def polyline(points, closed: bool = False) -> list[list[float]]:
    pts = [list(map(float, p)) for p in points]
    if closed:
        pts.append(pts[0])
    return [[*p, *q] for p, q in zip(pts[:-1], pts[1:])]


def legs(x0: float, y0: float, x1: float, y1: float, radius_m: float) -> list[list[float]]:
    """Four legs (circles) at the corners of a table or chair."""
    return [[x, y, radius_m] for x in (x0, x1) for y in (y0, y1)]


def _route(*points) -> np.ndarray:
    return np.array(points, float)


# -- lasers -----------------------------------------------------------------------------

# A 270° scanner with 1° beams and a 30 m reach (Hokuyo UTM-30LX class, as logged at 1°)
INDOOR_30M = LaserSpec("270deg-30m", n_beams=271, increment_rad=1 * DEG, max_range_m=30.0, range_sigma_m=0.012,
                       range_sigma_per_m=0.0005, dropout=0.005, far_dropout=0.1, mixed_pixel=0.3, stray=0.002)
# The same class with a 50 m reach (SICK LMS1xx class; dark surfaces drop out far away)
INDOOR_50M = LaserSpec("270deg-50m", n_beams=271, increment_rad=1 * DEG, max_range_m=50.0, range_sigma_m=0.012,
                       range_sigma_per_m=0.0004, dropout=0.005, far_dropout=0.4, mixed_pixel=0.3, stray=0.002)
# A 360° outdoor scanner, 80 m (SICK LMS5xx class); grass and foliage give stray returns
OUTDOOR_80M = LaserSpec("360deg-80m", n_beams=360, increment_rad=1 * DEG, max_range_m=80.0, range_sigma_m=0.02,
                        range_sigma_per_m=0.0005, dropout=0.02, far_dropout=0.5, mixed_pixel=0.15, stray=0.01)
# A low-cost 360° triangulation scanner of a home robot, 12 m (RPLIDAR class: noise ~ range)
HOME_12M = LaserSpec("360deg-12m", n_beams=360, increment_rad=1 * DEG, max_range_m=12.0, range_sigma_m=0.008,
                     range_sigma_per_m=0.004, dropout=0.01, far_dropout=0.2, mixed_pixel=0.3, stray=0.003,
                     range_min_m=0.15)


# -- the worlds ---------------------------------------------------------------------------

def office(rearranged: bool = False) -> World:
    """An office floor, 48 x 30 m: rooms round the outside off a ring corridor (2 m), two core blocks
    split by a cross corridor, so the corridors make two small loops and a large one. ``rearranged``:
    another day, the meeting table, the open-plan desks, two rooms' desks and the plant moved."""
    door = 0.9
    dx = 0.6 if rearranged else 0.0
    s = []
    s += rect(0, 0, 48, 30)
    # Ring corridor's outer side: the rooms' corridor walls, a door per room
    s += wall((0, 4), (48, 4), [(5.0, door), (8.5, door), (13.0, door), (18.0, door), (23.0, door),
                                (28.0, door), (32.5, door), (37.5, door), (43.0, door)])
    s += wall((0, 26), (48, 26), [(5.5, door), (9.5, door), (15.0, door), (21.0, door), (25.5, door),
                                  (30.0, door), (35.5, door), (41.0, door)])
    s += wall((4, 4), (4, 26), [(3.0, door), (8.5, door), (14.0, door), (19.5, door)])
    s += wall((44, 4), (44, 26), [(2.5, door), (7.5, door), (13.0, door), (19.0, door)])
    # Room partitions (irregular widths: the rooms differ)
    s += [[x, 0, x, 4] for x in (6, 11, 15.5, 21, 26, 30, 35.5, 40)]
    s += [[x, 26, x, 30] for x in (7, 12, 18, 23, 27.5, 33, 38, 43)]
    s += [[0, y, 4, y] for y in (10, 15, 21)]
    s += [[44, y, 48, y] for y in (9, 14.5, 20)]
    # West core block (6-23, 6-24): offices and a glass-walled meeting room on the cross corridor
    s += wall((6, 6), (23, 6), [(4.0, door), (11.0, door)])
    s += wall((6, 24), (23, 24), [(3.0, door), (13.0, door)])
    s += wall((6, 6), (6, 24), [(9.0, door)])
    s += wall((23, 6), (23, 12), [(3.0, door)]) + [[23, 18, 23, 24]]
    glass = [[23, 12, 23, 15], [23, 15, 23, 18]]
    s += wall((12, 6), (12, 24), [(3.0, door), (14.0, door)])
    s += wall((12, 15), (23, 15), [(5.5, door)])
    s += rect(15 + dx, 17, 19 + dx, 18.5)                          # meeting table (solid base)
    # East core block (25-42, 6-24): an open-plan office with desks, a glass lab front on the south
    s += [[25, 6, 28, 6]] + wall((34, 6), (42, 6), [(3.0, 1.2)])
    glass += [[28, 6, 31, 6], [31, 6, 34, 6]]
    s += wall((25, 24), (42, 24), [(5.0, door), (14.0, door)])
    s += wall((25, 6), (25, 24), [(14.0, door)])
    s += wall((42, 6), (42, 24), [(6.0, door)])
    s += [[25, 12, 34, 12], [34, 12, 34, 6.0]]                     # the lab (25-34, 6-12)
    s += rect(27, 8, 32, 9)                                        # lab bench
    s += rect(29, 15 + dx, 33, 16.2 + dx) + rect(35, 15, 39, 16.2) + rect(29 - dx, 19.5, 33 - dx, 20.7) \
        + rect(35, 19.5 - dx, 39, 20.7 - dx)                         # open-plan desks
    s += rect(40.5, 14, 41.5, 22)                                  # filing cabinets
    s += rect(7 + dx, 1, 10 + dx, 1.8) + rect(12, 0.4 + dx, 14.8, 1.2 + dx)   # desks in two south rooms
    s += rect(0.4, 11, 1.4, 14)                                    # a west room's cupboard
    plant = [[38.0, 9.0, 0.25]] if rearranged else [[36.5, 10.0, 0.25]]     # a plant in the open plan
    geometry = Geometry.build(s, circles=plant, glass_segments=glass)
    drives = {
        "loops": Drive("loops", _route(
            (5, 5), (13, 5), (13, 2.2), (13, 5), (24, 5), (24, 25), (5, 25), (5, 5),          # west loop
            (43, 5), (43, 25), (24, 25), (24, 5),                                             # east loop
            (37, 5), (37, 9), (37, 5), (43, 5), (43, 25), (5, 25), (5, 12.5), (2, 12.5),      # the large loop
            (5, 12.5), (5, 5)), revisits=True,
            description="the west loop, the east loop through the cross corridor, then the large loop; "
                        "into a south room, the open-plan office and a west room (about 290 m)"),
        "once": Drive("once", _route((5, 5), (43, 5), (43, 25), (5, 25)), revisits=False,
                      description="a U round three sides of the ring corridor, never back (96 m)"),
    }
    return World("office", "office floor with several loops", geometry, INDOOR_30M, drives, size_m=(48, 30))


def hall() -> World:
    """A large open hall, 60 x 40 m: 15 identical round pillars on a 10 m grid, a glass south façade
    with mullions every 2 m, doors to side rooms; from the middle the walls are 15-40 m away."""
    s = []
    # North wall with two 2 m doorways into short corridors; west wall with a double door to a lobby
    s += wall((0, 40), (60, 40), [(15.0, 2.0), (45.0, 2.0)])
    for x in (15.0, 45.0):
        s += [[x - 1, 40, x - 1, 44], [x + 1, 40, x + 1, 44], [x - 1, 44, x + 1, 44]]
    s += wall((0, 0), (0, 40), [(20.0, 2.5)]) + [[0, 21.25, -6, 21.25], [-6, 21.25, -6, 18.75], [-6, 18.75, 0, 18.75]]
    s += [[60, 0, 60, 40]]
    s += [[0, 0, 2, 0], [58, 0, 60, 0]]                           # façade ends
    mullions = [[x, 0.0, 0.08] for x in np.arange(2.0, 58.01, 2.0)]
    glass = [[x, 0.0, x + 2.0, 0.0] for x in np.arange(2.0, 57.99, 2.0)]
    pillars = [[x, y, 0.35] for x in (10, 20, 30, 40, 50) for y in (10, 20, 30)]
    s += rect(13.5, 33, 16.5, 35) + rect(37, 12.8, 39.5, 14) + rect(50, 36.5, 56, 39)   # kiosk, desk, stage
    geometry = Geometry.build(s, circles=mullions + pillars, glass_segments=glass)
    drives = {
        "sweep": Drive("sweep", _route((15, 15), (45, 15), (45, 25), (15, 25), (15, 15), (25, 15), (25, 35), (55, 35)),
                       revisits=True,
                       description="once round the middle pillars (back at the start once), then across to the "
                                   "far corner (140 m): few revisits"),
        "cross": Drive("cross", _route((5, 15), (35, 15), (35, 35), (55, 35)), revisits=False,
                       description="across the hall in three legs (70 m)"),
    }
    return World("hall", "large open hall with pillars", geometry, INDOOR_50M, drives, size_m=(60, 40))


def corridor() -> World:
    """A 300 m corridor, 2.2 m wide, closed at both ends: recessed doors on both sides every 8-16 m,
    three side rooms, a dead-end branch and a glass lab wall."""
    w, length = 2.2, 300.0
    rng = np.random.default_rng(2500)                           # the plan is fixed: one draw, always the same
    rooms = {75.0: 5.0, 160.0: 5.0, 230.0: 6.0}                 # north side rooms: centre x -> width
    branch, lab = (120.0, 2.0), (185.0, 195.0)                  # south branch (centre, width); glass lab x range
    north_doors, south_doors = [], []
    for side, doors in (("n", north_doors), ("s", south_doors)):
        x = 4.0 + rng.uniform(0, 6)
        while x < length - 4:
            clear = all(abs(x - c) > rw / 2 + 1.5 for c, rw in rooms.items()) if side == "n" else \
                (abs(x - branch[0]) > 3 and not lab[0] - 1.5 < x < lab[1] + 1.5)
            if clear:
                doors.append(x)
            x += rng.uniform(8, 16)
    s = [[0, 0, 0, w], [length, 0, length, w]]
    north_gaps = [(x, 1.0) for x in north_doors] + [(c, 1.2) for c in rooms]
    south_gaps = [(x, 1.0) for x in south_doors] + [branch, ((lab[0] + lab[1]) / 2, lab[1] - lab[0])]
    s += wall((0, w), (length, w), north_gaps)
    s += wall((0, 0), (length, 0), south_gaps)
    depth = 0.2                                                 # door recess: jambs and a closed leaf
    for x in north_doors:
        s += [[x - 0.5, w, x - 0.5, w + depth], [x + 0.5, w, x + 0.5, w + depth], [x - 0.5, w + depth, x + 0.5, w + depth]]
    for x in south_doors:
        s += [[x - 0.5, 0, x - 0.5, -depth], [x + 0.5, 0, x + 0.5, -depth], [x - 0.5, -depth, x + 0.5, -depth]]
    for c, rw in rooms.items():                                # open doorway, room 4 m deep, a table and a cabinet
        s += [[c - rw / 2, w, c - rw / 2, w + 4], [c - rw / 2, w + 4, c + rw / 2, w + 4], [c + rw / 2, w + 4, c + rw / 2, w]]
        s += rect(c + 0.8, w + 2.6, c + 2.0, w + 3.4) + rect(c - rw / 2, w + 3.3, c - rw / 2 + 0.5, w + 4)
    bx, bw = branch                                            # the dead-end branch, 8 m long, a door at its end
    s += [[bx - bw / 2, 0, bx - bw / 2, -8], [bx + bw / 2, 0, bx + bw / 2, -8]] + wall((bx - bw / 2, -8), (bx + bw / 2, -8), [(1.0, 0.9)])
    s += [[bx - 0.45, -8, bx - 0.45, -8.2], [bx + 0.45, -8, bx + 0.45, -8.2], [bx - 0.45, -8.2, bx + 0.45, -8.2]]
    glass = [[x, 0, x + 2.5, 0] for x in np.arange(lab[0], lab[1] - 0.1, 2.5)]
    s += [[lab[0], 0, lab[0], -5], [lab[0], -5, lab[1], -5], [lab[1], -5, lab[1], 0]]   # the lab behind the glass
    s += rect(lab[0] + 1, -3.2, lab[0] + 8, -2.4)                                        # its bench
    circles = [[x, 0.0, 0.05] for x in np.arange(lab[0] + 2.5, lab[1] - 0.1, 2.5)]      # glazing bars
    geometry = Geometry.build(s, circles=circles, glass_segments=glass)
    y = w / 2
    out = [(1.5, y)]
    for c in rooms:
        out += [(c, y), (c, w + 2.0), (c, y)]
    out += [(length - 1.5, y)]
    drives = {
        "out-and-back": Drive("out-and-back", _route(*out, (1.5, y)), revisits=True,
                              description="to the far end, into the three side rooms on the way, and back "
                                          "(610 m)"),
        "one-way": Drive("one-way", _route((1.5, y), (length - 1.5, y)), revisits=False,
                         description="from one end to the other (297 m)"),
    }
    return World("corridor", "300 m corridor with doors and few side rooms", geometry, INDOOR_30M, drives,
                 size_m=(length, w))


def campus() -> World:
    """A campus outdoors, 150 x 100 m: six buildings, an avenue of trees along the main path, trees
    scattered on the lawns, lamp posts and hedges; nothing at all beyond the buildings."""
    rng = np.random.default_rng(2501)
    s, glass = [], []
    s += polyline([(10, 60), (45, 60), (45, 75), (30, 75), (30, 90), (10, 90)], closed=True)   # L-shaped B1
    s += [[60, 65, 60, 85], [60, 85, 95, 85], [95, 85, 95, 65], [95, 65, 85, 65], [70, 65, 60, 65]]
    glass += [[70, 65, 75, 65], [75, 65, 80, 65], [80, 65, 85, 65]]                          # B2's glass front
    s += rect(110, 55, 140, 90) + rect(15, 10, 50, 35) + rect(70, 10, 85, 40) + rect(105, 10, 140, 30)
    s += [[112, 47 + 4.5, 125, 47 + 4.5], [55, 42, 65, 42]]                                    # hedges
    circles = [[x + rng.uniform(-0.5, 0.5), y, rng.uniform(0.18, 0.35)]                       # the avenue
               for x in np.arange(8.0, 146.0, 8.0) for y in (44.0, 50.0)]
    circles = [c for c in circles if not (111 < c[0] < 126 and c[1] > 47)]
    lawn = []
    while len(lawn) < 30:                                      # lawn trees, off the paths and buildings
        x, y = rng.uniform(52, 103), rng.uniform(52, 98)
        if 58 < x < 97 and 63 < y < 87 or abs(x - 102.5) < 3 or abs(y - 95) < 3 or abs(y - 47) < 4:
            continue
        if all(math.hypot(x - a, y - b) > 3 for a, b, _ in lawn):
            lawn.append([x, y, rng.uniform(0.15, 0.4)])
    posts = [[x, 45.5, 0.06] for x in np.arange(12.0, 146.0, 16.0)] + [[100.0, y, 0.06] for y in (55.0, 70.0, 85.0)]
    geometry = Geometry.build(s, circles=circles + lawn + posts, glass_segments=glass)
    drives = {
        "loop": Drive("loop", _route((55, 47), (102.5, 47), (102.5, 95), (5, 95), (5, 47), (55, 47)), revisits=True,
                      description="round the northern buildings by the avenue, the east lane, the north and west "
                                  "paths, back to the start (290 m)"),
        "traverse": Drive("traverse", _route((5, 47), (102.5, 47), (102.5, 5)), revisits=False,
                          description="along the avenue, then south between two buildings (140 m)"),
    }
    return World("campus", "campus-like outdoor space with trees", geometry, OUTDOOR_80M, drives,
                 motion=Motion(speed_mps=1.0, turn_rate_rad_s=0.5, scan_period_s=0.5), size_m=(150, 100))


# Warehouse racks: rows, bays and aisles (m)
RACK_ROWS = 8
RACK_Y0, RACK_PITCH, RACK_DEPTH = 4.0, 4.4, 1.3
RACK_HALVES = ((8.0, 24.5), (27.5, 44.0))     # x ranges; a 3 m cross aisle between them
BAY_M = 2.75


def warehouse() -> World:
    """A warehouse, 52 x 40 m: eight rows of back-to-back racks 36 m long with a cross aisle, 3.1 m
    aisles between them. At the laser's height a rack is its uprights and the pallets in its bays;
    a fifth of the bays are empty, and a beam goes through them into the next aisle."""
    rng = np.random.default_rng(2502)
    s = wall((0, 0), (52, 0), [(22.0, 4.0)]) + [[52, 0, 52, 40], [52, 40, 0, 40], [0, 40, 0, 0]]   # a dock door
    s += [[0, 35.5, 1.0, 35.5], [5.5, 35.5, 6.5, 35.5], [6.5, 35.5, 6.5, 40]]        # site office, glass window
    glass = [[1.0, 35.5, 5.5, 35.5]]
    circles = []
    for k in range(RACK_ROWS):
        y0 = RACK_Y0 + k * RACK_PITCH
        for x0, x1 in RACK_HALVES:
            edges = np.arange(x0, x1 + 1e-6, BAY_M)
            circles += [[x, y, 0.06] for x in edges for y in (y0 + 0.06, y0 + RACK_DEPTH - 0.06)]
            for a, b in zip(edges[:-1], edges[1:]):
                if rng.random() < 0.8:                                        # front pallet
                    s += rect(a + 0.12, y0 + 0.05, b - 0.12, y0 + 0.6)
                if rng.random() < 0.8:                                        # back pallet
                    s += rect(a + 0.12, y0 + RACK_DEPTH - 0.6, b - 0.12, y0 + RACK_DEPTH - 0.05)
    geometry = Geometry.build(s, circles=circles, glass_segments=glass)
    aisles = [RACK_Y0 + k * RACK_PITCH + RACK_DEPTH + (RACK_PITCH - RACK_DEPTH) / 2 for k in range(RACK_ROWS - 1)]
    snake = [(4.0, 2.0)]
    for i, y in enumerate(aisles):
        ends = (4.0, 48.0) if i % 2 == 0 else (48.0, 4.0)
        snake += [(ends[0], y), (ends[1], y)]
    drives = {
        "serpentine": Drive("serpentine", _route(*snake, (48.0, 2.0), (4.0, 2.0)), revisits=True,
                            description="up and down the seven aisles between the racks, then back to the start "
                                        "along the east and south aisles (415 m)"),
        "serpentine-once": Drive("serpentine-once", _route(*snake), revisits=False,
                                 description="up and down the seven aisles, never back (340 m)"),
    }
    return World("warehouse", "warehouse of long parallel racks", geometry, INDOOR_30M, drives, size_m=(52, 40))


def home(rearranged: bool = False) -> World:
    """A small home, 11 x 8 m: living room, open kitchen, two bedrooms and a bathroom off it; sofa,
    tables and chairs (legs), beds, cupboards, a plant; a glass patio door. ``rearranged``: another
    day, the armchair, the coffee table, the plant and the dining chairs moved."""
    door = 0.8
    d = 0.3 if rearranged else 0.0
    s = wall((0, 0), (11, 0), [(2.5, 2.0)]) + [[11, 0, 11, 8], [11, 8, 0, 8], [0, 8, 0, 0]]
    glass = [[1.5, 0, 3.5, 0]]
    s += wall((0, 5), (11, 5), [(2.5, door), (5.0, door), (8.5, door)])
    s += [[4, 5, 4, 8], [6, 5, 6, 8], [6.5, 0, 6.5, 3.2]]
    # Living room
    s += rect(0.2, 1.0, 1.1, 3.2) + rect(6.0, 0.8, 6.4, 2.6) + rect(4.3 + 2 * d, 0.3, 5.1 + 2 * d, 1.0)   # sofa, TV, armchair
    circles = legs(1.8 + d, 1.6 + d, 2.8 + d, 2.4 + d, 0.025) + [[0.5 + 2 * d, 4.5, 0.25], [3.2, 4.75, 0.12]]   # coffee table, plant, lamp
    # Kitchen: counters, fridge, dining table and four chairs
    s += rect(7.0, 0.0, 11.0, 0.6) + rect(10.4, 0.6, 11.0, 3.0) + rect(10.3, 3.3, 11.0, 4.0)
    circles += legs(7.6, 2.0, 9.0, 2.9, 0.03)
    for x0 in (7.7, 8.5):
        circles += legs(x0 + d / 2, 1.45 - d, x0 + 0.4 + d / 2, 1.85 - d, 0.015) \
            + legs(x0 - d / 2, 3.05 + d / 2, x0 + 0.4 - d / 2, 3.45 + d / 2, 0.015)   # chairs pulled out
    # Bedroom 1, bathroom, bedroom 2
    s += rect(0.3, 6.0, 1.9, 8.0) + rect(3.4, 6.5, 4.0, 7.9) + rect(2.0, 7.5, 2.4, 7.9)
    s += rect(4.0, 7.2, 6.0, 8.0) + rect(5.5, 5.8, 6.0, 6.4)
    circles += [[4.4, 6.5, 0.2]]
    s += rect(9.0, 5.8, 10.8, 7.8) + rect(6.2, 7.4, 7.6, 8.0) + rect(6.0, 5.3, 6.35, 6.6)
    circles += legs(6.7, 6.8, 7.1, 7.2, 0.015)
    geometry = Geometry.build(s, circles=circles, glass_segments=glass)
    drives = {
        "tour": Drive("tour", _route((3.8, 2.5), (3.8, 4.1), (9.8, 4.1), (9.8, 1.2), (9.8, 4.1), (8.5, 4.1), (8.5, 6.6),
                                     (8.5, 4.1), (5.0, 4.1), (5.0, 6.3), (5.0, 4.1), (2.5, 4.1), (2.5, 6.5), (2.5, 4.1),
                                     (3.8, 4.1), (3.8, 2.5)), revisits=True,
                      description="into the kitchen, both bedrooms and the bathroom, back to the start (38 m)"),
        "once": Drive("once", _route((1.6, 0.6), (3.6, 0.6), (3.6, 4.1), (9.8, 4.1), (9.8, 1.2)), revisits=False,
                      description="from the patio door through the living room into the kitchen (14 m)"),
    }
    return World("home", "small cluttered home", geometry, HOME_12M, drives,
                 motion=Motion(speed_mps=0.3, turn_rate_rad_s=0.5, scan_period_s=1.0), size_m=(11, 8))


BUILDERS = {"office": office, "hall": hall, "corridor": corridor, "campus": campus, "warehouse": warehouse,
            "home": home}


# Worlds whose furniture moves between days (``get_world(name, rearranged=True)``)
REARRANGEABLE = ("office", "home")


@lru_cache(maxsize=None)
def get_world(name: str, rearranged: bool = False) -> World:
    """The world called ``name`` (built once per process); ``rearranged``: as it is another day, its
    furniture moved (the same as the plan for worlds without furniture, see ``REARRANGEABLE``)."""
    if name not in BUILDERS:
        raise WorldError(f"unknown world {name!r} (have: {', '.join(BUILDERS)})")
    if rearranged and name not in REARRANGEABLE:
        return get_world(name)
    return BUILDERS[name](rearranged=True) if rearranged else BUILDERS[name]()


__all__ = ["BUILDERS", "REARRANGEABLE", "get_world", "office", "hall", "corridor", "campus", "warehouse", "home"]
