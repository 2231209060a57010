"""The controller's observation: an ego-centric 3-layer occupancy grid plus the ego speed.

The region of interest (ROI) is a rectangle aligned with the ego heading, ``length_m`` = 20 m
along the heading and ``width_m`` = 15 m across it, cut into cells of ``cell_m`` = 0.5 m: a grid
of 40 rows x 30 columns. Axis order of :attr:`Observation.grid` is ``[layer, row, column]``:

- rows run along the heading, row 0 the farthest ahead: row ``r`` covers the ego-frame band
  ``ahead_m - (r + 1) * cell_m < x <= ahead_m - r * cell_m``; with ``ahead_m`` = 16 m the ROI
  reaches 16 m ahead of the ego's centre and 4 m behind it;
- columns run across it, column 0 the leftmost: column ``c`` covers
  ``width_m / 2 - (c + 1) * cell_m < y <= width_m / 2 - c * cell_m`` (y to the left).

So the ego's centre (x = y = 0) lies in cell (32, 15), the paper's (4L/5l, W/2w), on that cell's
front-left corner. Layers:

0. occupancy: 1 where the ego's 4.5 m x 2.0 m footprint overlaps the cell (a positive area;
   rows 27-36, columns 13-16) or a pedestrian's centre lies in it, else 0;
1. the pedestrian's speed relative to the ego, |v_ped - v_ego| (m/s), in its cell, else 0;
2. the pedestrian's heading (its walking direction) relative to the ego heading (degrees, in
   (-180, 180]), else 0.

With ``ObsConfig(subcell=True)`` (not the paper's; off by default) two more layers say where in
its cell the pedestrian's centre lies, so that a learner can tell 0.05 m from 0.45 m of room:

3. along: (x - the cell centre's x) / cell_m, in (-0.5, 0.5], positive ahead, else 0;
4. across: (y - the cell centre's y) / cell_m, in (-0.5, 0.5], positive to the left, else 0.

(The cell centre of row ``r`` is at ``x = ahead_m - (r + 0.5) * cell_m``, of column ``c`` at
``y = width_m / 2 - (c + 0.5) * cell_m``; centre + offset x cell_m gives the position back.)

With ``ObsConfig(velocity=True)`` (not the paper's either) two more layers, after the offsets
when both are on, give the pedestrian's own walking velocity in the ego frame (m/s; 0 while it
waits for the car), so that where it will be is a straight line a learner can extend; layer 1
mixes it with the ego speed (|v_ped - v_ego| is about the ego speed whenever the car moves):

5 (or 3 without offsets). along: v_ped . heading, positive walking the way the car drives;
6 (or 4). across: v_ped . left, positive walking to the car's left.

With ``ObsConfig(path=True)`` (not the paper's) one more layer, the last, shows the car's own
path ahead, which the car knows (it is the traversal it drives):

last. path: 1 in each cell holding one of the route's next :data:`PATH_POINTS` points (from the
      car's route segment on, every half metre), else 0; it is written by the route, never by
      a pedestrian, so a pedestrian on the path keeps it.

A pedestrian is marked in the one cell holding its centre (a pedestrian is about one cell wide).
When several pedestrians share a cell the one in the lowest slot gives layers 1 and 2, so the
grid is a deterministic function of the state. Everything is vectorised over pedestrians: two
scatters of P entries and a gather of P entries per grid, into one freshly written grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from crowdsim import pedestrians as ped_lib
from crowdsim.geometry import to_local

N_LAYERS = 3  # the paper's layers; ObsConfig.n_layers adds 2 for offsets, 2 for velocities
OCCUPANCY, REL_SPEED, REL_HEADING, OFFSET_ALONG, OFFSET_ACROSS = 0, 1, 2, 3, 4
PATH_WAYPOINTS = 20  # route points ahead of the car's segment shown by the path layer (1 m apart)
PATH_POINTS = 2 * PATH_WAYPOINTS + 1  # with the midpoints: every half metre, 20 m of path


@dataclass(frozen=True)
class ObsConfig:
    """Geometry of the ego-centric grid (metres). Defaults are the paper's 40 x 30 grid."""

    length_m: float = 20.0  # ROI extent along the ego heading
    width_m: float = 15.0  # ROI extent across it
    cell_m: float = 0.5
    ahead_m: float = 16.0  # of the ROI length, how much lies ahead of the ego's centre
    subcell: bool = False  # True: layers 3 and 4, the centre's offset within its cell
    velocity: bool = False  # True: two layers of the pedestrian's own velocity (ego frame)
    path: bool = False  # True: a last layer marking the car's own path ahead

    def __post_init__(self):
        for name in ("subcell", "velocity", "path"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"ObsConfig.{name}: must be True or False "
                                 f"(got {getattr(self, name)!r})")
        checks = {
            "cell_m": self.cell_m > 0,
            "length_m": self.length_m > 0 and _whole(self.length_m / self.cell_m),
            "width_m": self.width_m > 0 and _whole(self.width_m / self.cell_m),
            "ahead_m": 0 < self.ahead_m < self.length_m and _whole(self.ahead_m / self.cell_m),
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(
                    f"ObsConfig.{name}: invalid value {getattr(self, name)!r} (extents must be "
                    f"positive whole multiples of cell_m={self.cell_m!r}, ahead_m < length_m)"
                )

    @property
    def n_rows(self) -> int:
        return round(self.length_m / self.cell_m)

    @property
    def n_cols(self) -> int:
        return round(self.width_m / self.cell_m)

    @property
    def n_layers(self) -> int:
        """3 (the paper's layers), + 2 with the sub-cell offsets, + 2 with the velocities, + 1
        with the path."""
        return N_LAYERS + 2 * self.subcell + 2 * self.velocity + self.path

    @property
    def n_pedestrian_layers(self) -> int:
        """The layers a pedestrian writes: all but the path's."""
        return self.n_layers - self.path

    @property
    def shape(self) -> tuple[int, int, int]:
        """(layers, rows, columns) of the grid: (3, 40, 30) by default."""
        return (self.n_layers, self.n_rows, self.n_cols)

    @property
    def ego_cell(self) -> tuple[int, int]:
        """(row, column) of the cell holding the ego's centre: (32, 15) by default."""
        return round(self.ahead_m / self.cell_m), round(0.5 * self.width_m / self.cell_m)


def _whole(x: float) -> bool:
    return abs(x - round(x)) < 1e-9


@struct.dataclass
class Observation:
    """What the controller sees each step (vmapped: a leading batch axis on both fields)."""

    grid: jax.Array  # f32[L, 40, 30], L = 3, 5 or 7 layers: [layer, row, column] (module doc)
    speed: jax.Array  # f32[], m/s: the ego speed, the network's second input


def footprint_mask(config: ObsConfig, length_m: float, width_m: float) -> np.ndarray:
    """bool[rows, cols]: cells whose area overlaps the ego footprint (centred on the ego)."""
    c, hl, hw = config.cell_m, 0.5 * length_m, 0.5 * width_m
    r = np.arange(config.n_rows)
    k = np.arange(config.n_cols)
    x_hi, x_lo = config.ahead_m - r * c, config.ahead_m - (r + 1) * c
    y_hi, y_lo = 0.5 * config.width_m - k * c, 0.5 * config.width_m - (k + 1) * c
    rows = (x_lo < hl) & (x_hi > -hl)
    cols = (y_lo < hw) & (y_hi > -hw)
    return rows[:, None] & cols[None, :]


def cell_index(local_xy, config: ObsConfig):
    """(row i32[...], col i32[...], inside bool[...]) of ego-frame points f32[..., 2] (metres)."""
    row = jnp.floor((config.ahead_m - local_xy[..., 0]) / config.cell_m).astype(jnp.int32)
    col = jnp.floor((0.5 * config.width_m - local_xy[..., 1]) / config.cell_m).astype(jnp.int32)
    inside = (row >= 0) & (row < config.n_rows) & (col >= 0) & (col < config.n_cols)
    return row, col, inside


_ATAN = (-0.3333314528, 0.1999355085, -0.1420889944, 0.1065626393, -0.0752896400,
         0.0429096138, -0.0161657367, 0.0028662257)  # Abramowitz & Stegun 4.4.49


def atan2(y, x):
    """atan2 in (-pi, pi] from a polynomial (error < 3e-7 rad, that of jnp.arctan2 in float32).

    XLA's CPU arctan2 does not vectorise (it would be the largest single cost of a grid); this
    one, of multiplies and selects, does. atan2(0, 0) = 0.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    a = jnp.minimum(ax, ay) / jnp.maximum(jnp.maximum(ax, ay), 1e-30)
    s = a * a
    poly = jnp.float32(_ATAN[-1])
    for c in _ATAN[-2::-1]:
        poly = poly * s + jnp.float32(c)
    r = a + a * s * poly
    r = jnp.where(ay > ax, jnp.float32(0.5 * np.pi) - r, r)
    r = jnp.where(x < 0, jnp.float32(np.pi) - r, r)
    return jnp.where(y < 0, -r, r)


def pedestrian_cells(
    car_pos, car_yaw, car_speed, ped_pos, ped_vel, ped_dir, ped_active, config: ObsConfig,
):
    """What each pedestrian writes into the grid of one ego: (cell i32[P], values f32[L, P]),
    L the layers a pedestrian writes (``config.n_pedestrian_layers``).

    ``cell`` is the flat index ``row * n_cols + col`` of the cell a pedestrian writes, or
    ``n_rows * n_cols`` where it writes nothing (outside the ROI, inactive, or a lower slot
    already holds its cell); ``values`` are its layer values there. Arguments as
    :func:`ego_grid`. At most one pedestrian writes any cell.
    """
    local, row, col, inside = _in_view(ped_pos, ped_active, car_pos, car_yaw, config)
    # Inactive pedestrians and those outside the ROI write nothing; of several in one cell,
    # the lowest slot writes.
    cell = distinct_cells(row, col, inside, config)
    return cell, pedestrian_values(local, row, col, ped_vel, ped_dir, car_yaw, car_speed,
                                   config)


def _in_view(ped_pos, ped_active, car_pos, car_yaw, config: ObsConfig):
    """(local f32[P, 2] m, row i32[P], col i32[P], inside bool[P]): each pedestrian in the
    ego's frame, its cell, and whether it is active and inside the ROI."""
    local = to_local(ped_pos, car_pos, car_yaw)
    row, col, inside = cell_index(local, config)
    return local, row, col, inside & ped_active


def pedestrian_values(local, row, col, ped_vel, ped_dir, car_yaw, car_speed,
                      config: ObsConfig):
    """f32[L, K]: the layer values K pedestrians write (their ego-frame positions local
    f32[K, 2] m and cells row, col i32[K] of :func:`cell_index`; velocities ped_vel and
    walking directions ped_dir f32[K, 2] in the world frame; the ego's yaw rad and speed m/s),
    L = ``config.n_pedestrian_layers``, whether or not they are in the ROI."""
    c, s = jnp.cos(car_yaw), jnp.sin(car_yaw)
    rel = ped_vel - car_speed * jnp.stack([c, s])
    rel_speed = jnp.sqrt(jnp.sum(rel * rel, axis=-1))
    # the walking direction in the ego frame, whose angle is the relative heading
    fwd = c * ped_dir[:, 0] + s * ped_dir[:, 1]
    left = -s * ped_dir[:, 0] + c * ped_dir[:, 1]
    rel_heading = jnp.float32(180.0 / np.pi) * atan2(left, fwd)
    layers = [jnp.ones_like(rel_speed), rel_speed, rel_heading]
    if config.subcell:
        cm = config.cell_m
        layers.append((local[:, 0] - (config.ahead_m - (row + 0.5) * cm)) / cm)
        layers.append((local[:, 1] - (0.5 * config.width_m - (col + 0.5) * cm)) / cm)
    if config.velocity:
        layers.append(c * ped_vel[:, 0] + s * ped_vel[:, 1])
        layers.append(-s * ped_vel[:, 0] + c * ped_vel[:, 1])
    return jnp.stack(layers)


def _running_count(mask):
    """i32[P]: how many of mask bool[P] are set up to and including each entry (an inclusive
    prefix sum by log2(P) shifted adds: XLA's CPU cumsum is a slow windowed reduction)."""
    count = mask.astype(jnp.int32)
    shift = 1
    while shift < count.shape[0]:
        count = count + jnp.pad(count[:-shift], (shift, 0))
        shift *= 2
    return count


PAGE_SIZE = 4  # writers per page of :func:`pedestrian_pages` (fastest of 2-48 in the engine)


def pedestrian_pages(
    car_pos, car_yaw, car_speed, ped_pos, ped_vel, ped_dir, ped_active, config: ObsConfig,
    page_size: int = PAGE_SIZE,
):
    """:func:`pedestrian_cells` of the pedestrians that write a cell only, `page_size` at a
    time: (n_pages i32[], page), ``page(q)`` (q i32[] in [0, n_pages)) returning (cell
    i32[K], values f32[L, K]), K = `page_size`, for the writers of ranks q K to (q + 1) K - 1
    in slot order (cell ``n_rows * n_cols`` past the last one).

    The pages in order hold exactly the writes of :func:`pedestrian_cells` in slot order (its
    cells; its values up to a multiply-add's rounding). What a page costs grows with K, not
    with the slots P: a few dozen of a crowd's hundreds of pedestrians are in view. Arguments
    as :func:`ego_grid`.
    """
    if isinstance(page_size, bool) or not isinstance(page_size, int) or page_size < 1:
        raise ValueError(f"page_size: must be a positive integer (got {page_size!r})")
    n_cells = config.n_rows * config.n_cols
    local, row, col, inside = _in_view(ped_pos, ped_active, car_pos, car_yaw, config)
    cell = distinct_cells(row, col, inside, config)
    writes = cell < n_cells
    n_writers = jnp.sum(writes, dtype=jnp.int32)
    n_pages = (n_writers + page_size - 1) // page_size
    # The slot of each writer by rank, padded to whole pages with slot 0 (which then writes
    # nothing: its cell is replaced below).
    n_slots = cell.shape[0]
    ranked = -(-n_slots // page_size) * page_size
    slots = jnp.arange(n_slots, dtype=jnp.int32)
    # every index distinct: the writers' ranks, and past the end for the others (dropped)
    rank = jnp.where(writes, _running_count(writes) - 1, ranked + slots)
    slot_of = jnp.zeros(ranked, jnp.int32).at[rank].set(slots, mode="drop",
                                                        unique_indices=True)

    def page(q):
        idx = jax.lax.dynamic_slice_in_dim(slot_of, q * page_size, page_size)
        ranks = q * page_size + jnp.arange(page_size, dtype=jnp.int32)
        values = pedestrian_values(local[idx], row[idx], col[idx], ped_vel[idx], ped_dir[idx],
                                   car_yaw, car_speed, config)
        return jnp.where(ranks < n_writers, cell[idx], n_cells), values

    return n_pages, page


def background(config: ObsConfig, footprint: np.ndarray) -> np.ndarray:
    """f32[L, rows * cols]: the grid with nobody in it (the ego footprint in layer 0)."""
    base = np.zeros((config.n_layers, config.n_rows * config.n_cols), np.float32)
    base[OCCUPANCY] = footprint.reshape(-1)
    return base


def distinct_cells(row, col, inside, config: ObsConfig):
    """i32[K]: the flat cell of each of K points (row, col i32[K] and inside bool[K] from
    :func:`cell_index`, `inside` also false for points to leave out), or ``n_rows * n_cols``
    where it is not inside or an earlier point already holds its cell."""
    n_cells = config.n_rows * config.n_cols
    flat = jnp.where(inside, row * config.n_cols + col, n_cells)
    slot = jnp.arange(flat.shape[0], dtype=jnp.int32)
    winner = jnp.full(n_cells, flat.shape[0], jnp.int32).at[flat].min(slot, mode="drop")
    first = inside & (jnp.take(winner, flat, mode="fill", fill_value=-1) == slot)
    return jnp.where(first, flat, n_cells)


def path_cells(car_pos, car_yaw, car_seg, route, config: ObsConfig):
    """i32[PATH_POINTS]: the distinct cells (flat index; ``n_rows * n_cols`` for none) of the
    route's next points, from segment `car_seg` on, every half metre (the path layer).
    route: :class:`crowdsim.vehicle.Route`."""
    idx = jnp.minimum(car_seg + jnp.arange(PATH_WAYPOINTS + 1), route.n - 1)
    pts = route.xy[idx]  # f32[W + 1, 2]
    mid = 0.5 * (pts[:-1] + pts[1:])
    both = jnp.stack([pts[:-1], mid], axis=1).reshape(-1, 2)
    points = jnp.concatenate([both, pts[-1:]])  # f32[PATH_POINTS, 2], in path order
    return distinct_cells(*cell_index(to_local(points, car_pos, car_yaw), config), config)


def ego_grid(
    car_pos, car_yaw, car_speed, ped_pos, ped_vel, ped_dir, ped_active,
    config: ObsConfig, footprint: np.ndarray, path_cell=None,
) -> Observation:
    """The grid observation of one ego among P pedestrians.

    car_pos f32[2] m, car_yaw f32[] rad, car_speed f32[] m/s; ped_pos f32[P, 2] m, ped_vel
    f32[P, 2] m/s (world frame), ped_dir f32[P, 2] walking direction (world frame, any length;
    zero reads as the ego heading), ped_active bool[P]; footprint bool[rows, cols] from
    :func:`footprint_mask`; path_cell i32[K] (:func:`path_cells`), needed with
    ``config.path``. Returns an :class:`Observation`.
    """
    if config.path and path_cell is None:
        raise ValueError("ObsConfig.path: the path layer needs the route (path_cell)")
    cell, values = pedestrian_cells(car_pos, car_yaw, car_speed, ped_pos, ped_vel, ped_dir,
                                    ped_active, config)
    # The ego footprint is the background of layer 0; a pedestrian's cell is overwritten with
    # its values. Only winners write, at most one per cell, so the "set" is deterministic.
    n_ped = config.n_pedestrian_layers
    grid = jnp.asarray(background(config, footprint))
    grid = grid.at[:n_ped, cell].set(values, mode="drop")
    if config.path:
        grid = grid.at[n_ped, path_cell].set(1.0, mode="drop")
    return Observation(
        grid=grid.reshape(config.n_layers, config.n_rows, config.n_cols),
        speed=jnp.asarray(car_speed, jnp.float32),
    )


def observe_cells(car, peds, config: ObsConfig, route=None):
    """What :func:`observe` writes, without the grid: (cell i32[P], values f32[L, P]) of
    :func:`pedestrian_cells` for a :class:`~crowdsim.vehicle.Vehicle` among
    :class:`Pedestrians`, and the :func:`path_cells` of its `route` (None without the path
    layer)."""
    cell, values = pedestrian_cells(car.pos, car.yaw, car.speed, peds.pos,
                                    ped_lib.velocity(peds), peds.dest - peds.pos, peds.active,
                                    config)
    return cell, values, _path_of(car, config, route)


def _path_of(car, config: ObsConfig, route):
    """The :func:`path_cells` of the car's `route` with the path layer, else None."""
    if not config.path:
        return None
    if route is None:
        raise ValueError("ObsConfig.path: the path layer needs the car's route")
    return path_cells(car.pos, car.yaw, car.seg, route, config)


def observe_pages(car, peds, config: ObsConfig, route=None, page_size: int = PAGE_SIZE):
    """:func:`observe_cells` with the pedestrians in view as :func:`pedestrian_pages`:
    (n_pages i32[], page, path_cell)."""
    n_pages, page = pedestrian_pages(car.pos, car.yaw, car.speed, peds.pos,
                                     ped_lib.velocity(peds), peds.dest - peds.pos,
                                     peds.active, config, page_size)
    return n_pages, page, _path_of(car, config, route)


def observe(car, peds, config: ObsConfig, footprint: np.ndarray, route=None) -> Observation:
    """:func:`ego_grid` of a :class:`~crowdsim.vehicle.Vehicle` among :class:`Pedestrians`
    (`route`, the car's :class:`~crowdsim.vehicle.Route`, for the path layer)."""
    path_cell = observe_cells(car, peds, config, route)[2] if config.path else None
    return ego_grid(
        car.pos, car.yaw, car.speed, peds.pos, ped_lib.velocity(peds), peds.dest - peds.pos,
        peds.active, config, footprint, path_cell,
    )
