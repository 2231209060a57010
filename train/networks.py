"""Q-networks on the ego-centric grid and the ego speed (Flax linen).

Both take an :class:`crowdsim.Observation`-like pytree ``obs`` with ``obs.grid f32[..., L, H, W]``
(layers: occupancy 0/1, relative speed m/s, relative heading degrees, then those its
``ObsConfig`` adds: the sub-cell offsets in cells and/or the walking velocities in m/s, so L is
3, 5 or 7, see :mod:`crowdsim.observation`) and ``obs.speed f32[...]`` (m/s), and return
Q-values ``f32[..., n_actions]``. Inputs are scaled to about unit range first (speeds / 10 m/s,
headings / 180 degrees, the added layers as they are); the grid may be stored as float16.

- :class:`PaperQNetwork` the published controller: 3 x [conv 64 3x3 stride 1, ReLU,
  average pool 5x5 stride 3], flatten, concat ego speed, FC 512-256-64 (ReLU), 4 outputs. The
  pools use "SAME" padding so that the 40 x 30 grid (the earlier paper's was 80 x 60) survives
  three of them: 40 x 30 -> 14 x 10 -> 5 x 4 -> 2 x 2, i.e. 256 features before the speed.
- :class:`LightQNetwork` a cheaper variant for the 2-core CPU budget: three strided 3x3 convs
  (16, 32, 32 filters) and FC 256-64.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

SPEED_SCALE_MPS = 10.0  # the speed limit
HEADING_SCALE_DEG = 180.0


def _same_pad(x, k: int, stride: int):
    """x [B, H, W, C] zero-padded as "SAME" for a k x k window; returns (x, Ho, Wo)."""
    _, h, w, _ = x.shape
    ho, wo = -(-h // stride), -(-w // stride)
    ph, pw = max((ho - 1) * stride + k - h, 0), max((wo - 1) * stride + k - w, 0)
    x = jnp.pad(x, ((0, 0), (ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2), (0, 0)))
    return x, ho, wo


def _windows(x, k: int, stride: int):
    """The k*k shifted strided views of x [B, H, W, C] ("SAME"), each [B, Ho, Wo, C]."""
    x, ho, wo = _same_pad(x, k, stride)
    return [x[:, i: i + (ho - 1) * stride + 1: stride, j: j + (wo - 1) * stride + 1: stride, :]
            for i in range(k) for j in range(k)]


class Conv(nn.Module):
    """k x k convolution, "SAME" padding, as slices + one matmul (im2col).

    Same result as ``nn.Conv(features, (k, k), strides, padding="SAME")`` with kernel
    f32[k, k, C, F]. Why not ``nn.Conv``: on XLA's CPU backend a convolution inside a
    ``lax.scan``/``while`` body runs about 10x slower than at top level, and the trainer is one
    scan; slices and a dot do not have that problem.
    """

    features: int
    kernel_size: int = 3
    stride: int = 1

    @nn.compact
    def __call__(self, x):
        k, c = self.kernel_size, x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        cols = jnp.concatenate(_windows(x, k, self.stride), axis=-1)
        return cols @ kernel.reshape(k * k * c, self.features) + bias


def avg_pool(x, k: int, stride: int):
    """Average pool, "SAME" zero padding counted in the mean (as ``nn.avg_pool``), by slices."""
    return sum(_windows(x, k, stride)) / (k * k)


def _inputs(obs):
    """(grid f32[B, H, W, L] scaled, speed f32[B, 1] scaled) with leading dims flattened."""
    grid = jnp.asarray(obs.grid).astype(jnp.float32)
    lead = grid.shape[:-3]
    grid = grid.reshape((-1,) + grid.shape[-3:])
    extra = grid.shape[1] - 3  # the sub-cell offsets (cells, already within +-0.5)
    scale = jnp.array([1.0, 1.0 / SPEED_SCALE_MPS, 1.0 / HEADING_SCALE_DEG] + [1.0] * extra,
                      jnp.float32)
    grid = jnp.transpose(grid * scale[:, None, None], (0, 2, 3, 1))
    speed = jnp.asarray(obs.speed, jnp.float32).reshape(-1, 1) / SPEED_SCALE_MPS
    return grid, speed, lead


class PaperQNetwork(nn.Module):
    """The published Q-network (see the module docstring); f32[..., n_actions]."""

    n_actions: int = 4
    filters: int = 64
    hidden: tuple[int, ...] = (512, 256, 64)

    @nn.compact
    def __call__(self, obs):
        x, speed, lead = _inputs(obs)
        for _ in range(3):
            x = nn.relu(Conv(self.filters, 3, 1)(x))
            x = avg_pool(x, 5, 3)
        x = jnp.concatenate([x.reshape(x.shape[0], -1), speed], axis=-1)
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        q = nn.Dense(self.n_actions)(x)
        return q.reshape(lead + (self.n_actions,))


class LightQNetwork(nn.Module):
    """A lighter Q-network for CPU training; f32[..., n_actions].

    3 x [conv 3x3 stride 2 (SAME), ReLU] with 16, 32, 32 filters: 40 x 30 -> 20 x 15 -> 10 x 8
    -> 5 x 4 (640 features), concat ego speed, FC 256-64 (ReLU), n_actions outputs. The first
    layer costs 1/30 of the paper's, which works at full resolution.
    """

    n_actions: int = 4
    filters: tuple[int, ...] = (16, 32, 32)
    hidden: tuple[int, ...] = (256, 64)

    @nn.compact
    def __call__(self, obs):
        x, speed, lead = _inputs(obs)
        for f in self.filters:
            x = nn.relu(Conv(f, 3, 2)(x))
        x = jnp.concatenate([x.reshape(x.shape[0], -1), speed], axis=-1)
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        q = nn.Dense(self.n_actions)(x)
        return q.reshape(lead + (self.n_actions,))


class SmallHead(nn.Module):
    """:class:`SmallQNetwork` after its patch layer: f32[B, n_actions] from the patch
    pre-activations f32[B, 10, 8, F] and the scaled ego speed f32[B, 1]."""

    n_actions: int = 4
    filters: int = 32
    hidden: int = 128
    out_bias: float = 0.0  # initial bias of the outputs

    @nn.compact
    def __call__(self, patches, speed):
        x = nn.relu(patches)
        x = nn.relu(Conv(self.filters, 3, 2)(x))
        x = jnp.concatenate([x.reshape(x.shape[0], -1), speed], axis=-1)
        x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.n_actions, bias_init=nn.initializers.constant(self.out_bias))(x)


class SmallQNetwork(nn.Module):
    """The shipped controller's Q-network, cheap enough to drive every Monte Carlo run.

    Patch layer: a 4 x 4 stride-4 convolution (16 filters) on the scaled grid padded from 30
    to 32 columns (one zero column each side): 40 x 30 -> 10 x 8 patches of 2 m x 2 m, ReLU;
    conv 3x3 stride 2 (SAME), 32 filters, ReLU: 5 x 4 (640 features); concat ego speed; FC 128
    (ReLU); n_actions outputs. The patch layer is linear in the grid, and the grid is the
    ego-footprint background plus at most one pedestrian per cell, so
    :func:`small_q_from_cells` computes the same Q-values from the pedestrians directly,
    without building the grid (what the Monte Carlo engine uses).

    With ``critic=True`` (the "small_safe" network, :mod:`train.safety`) a second head of the
    same shape (its own weights, called "critic") reads the same patch layer and the outputs
    are f32[..., 2 * n_actions]: the Q-values, then the critic's collision logits, which start
    at ``CRITIC_INIT_LOGIT`` (a collision probability of about 0.01: an untrained critic allows
    every action).
    """

    n_actions: int = 4
    patch_filters: int = 16
    filters: int = 32
    hidden: int = 128
    critic: bool = False

    @nn.compact
    def __call__(self, obs):
        grid = jnp.asarray(obs.grid).astype(jnp.float32)
        lead = grid.shape[:-3]
        grid = grid.reshape((-1,) + grid.shape[-3:])
        b, n_layers, h, w = grid.shape
        kernel = self.param("patch_kernel", nn.initializers.lecun_normal(),
                            (n_layers * PATCH * PATCH, self.patch_filters))
        bias = self.param("patch_bias", nn.initializers.zeros, (self.patch_filters,))
        grid = grid * layer_scale(n_layers)[:, None, None]
        grid = jnp.pad(grid, ((0, 0), (0, 0), (0, 0), (1, 1)))
        grid = grid.reshape(b, n_layers, h // PATCH, PATCH, (w + 2) // PATCH, PATCH)
        k = kernel.reshape(n_layers, PATCH, PATCH, self.patch_filters)
        patches = jnp.einsum("blhpwq,lpqf->bhwf", grid, k) + bias
        speed = jnp.asarray(obs.speed, jnp.float32).reshape(-1, 1) / SPEED_SCALE_MPS
        out = jnp.concatenate([small_head(self, head, head)(patches, speed)
                               for head in head_names(self)], axis=-1)
        return out.reshape(lead + (out.shape[-1],))


class SafeSmallQNetwork(SmallQNetwork):
    """:class:`SmallQNetwork` with its safety critic (``critic=True``): "small_safe"."""

    critic: bool = True


CRITIC_INIT_LOGIT = -4.6  # sigmoid(-4.6) = 0.0100


def head_names(network: SmallQNetwork) -> tuple[str, ...]:
    """The heads on the patch layer, in output order: "head" (the Q-values), then "critic"
    when the network has one."""
    return ("head", "critic") if network.critic else ("head",)


def small_head(network: SmallQNetwork, head: str, name: str | None = None) -> SmallHead:
    """The network's :class:`SmallHead` called `head` (a submodule named `name` inside
    ``__call__``; unnamed to be applied on its own parameters). Functions, not methods: a
    method of an unbound module would run inside a module context."""
    bias = CRITIC_INIT_LOGIT if head == "critic" else 0.0
    return SmallHead(network.n_actions, network.filters, network.hidden, out_bias=bias,
                     name=name)


PATCH = 4  # the patch layer's window and stride (cells)


def layer_scale(n_layers: int):
    """f32[L]: what each grid layer is multiplied by before the network (speeds / 10 m/s,
    headings / 180 degrees, the rest as they are)."""
    return jnp.array([1.0, 1.0 / SPEED_SCALE_MPS, 1.0 / HEADING_SCALE_DEG]
                     + [1.0] * (n_layers - 3), jnp.float32)


def small_q_from_cells(network: SmallQNetwork, params, cell, values, speed, background,
                       n_rows: int, n_cols: int, path_cell=None):
    """f32[n_actions] (f32[2 * n_actions] with the critic): :class:`SmallQNetwork`'s outputs
    for one ego, from what each pedestrian (and the path) writes into its grid instead of the
    grid: :func:`small_q_from_pages` with all P pedestrians on one page.

    cell i32[P], values f32[Lp, P]: :func:`crowdsim.observation.pedestrian_cells` (cells
    ``n_rows * n_cols`` write nothing); the other arguments as :func:`small_q_from_pages`.
    """
    return small_q_from_pages(network, params, 1, lambda q: (cell, values), speed, background,
                              n_rows, n_cols, path_cell)


def small_q_from_pages(network: SmallQNetwork, params, n_pages, page, speed, background,
                       n_rows: int, n_cols: int, path_cell=None):
    """f32[n_actions] (f32[2 * n_actions] with the critic): :class:`SmallQNetwork`'s outputs
    for one ego from what the pedestrians in view write into its grid, a page at a time
    (equal to ``network.apply(params, obs)`` up to float summation order).

    n_pages i32[] and page (i32[] -> (cell i32[K], values f32[Lp, K])):
    :func:`crowdsim.observation.pedestrian_pages` (cells ``n_rows * n_cols`` write nothing);
    speed f32[] m/s; background f32[L, n_rows * n_cols]: :func:`crowdsim.observation.background`;
    path_cell i32[K'] the path layer's cells (:func:`crowdsim.observation.path_cells`, the
    last layer) or None without it. The patch layer is linear in the grid: that of the
    background (a constant) plus that of what the pedestrians and the path add to it (layer 0
    adds only where the background is 0: a pedestrian on the ego footprint writes the 1
    already there), each written cell's kernel rows scatter-added to its patch, page by page.
    Its cost grows with the pedestrians in view, not with the slots of the crowd.
    """
    p = params["params"]
    bg = jnp.asarray(background)
    n_layers = bg.shape[0]
    f = network.patch_filters
    n_pc = (n_cols + 2) // PATCH  # patch columns of the grid padded by one column each side
    n_patch = n_rows // PATCH * n_pc
    kernel = p["patch_kernel"].reshape(n_layers, PATCH, PATCH, f)
    scale = layer_scale(n_layers)
    base = jnp.pad(bg.reshape(1, n_layers, n_rows, n_cols) * scale[:, None, None],
                   ((0, 0), (0, 0), (0, 0), (1, 1)))
    base = base.reshape(1, n_layers, n_rows // PATCH, PATCH, n_pc, PATCH)
    base = jnp.einsum("blhpwq,lpqf->bhwf", base, kernel)[0].reshape(n_patch, f)

    def add_page(q, added):
        cell, values = page(q)
        n_ped = values.shape[0]
        safe = jnp.where(cell < n_rows * n_cols, cell, 0)
        delta = values.at[0].set(1.0 - bg[0][safe]) * scale[:n_ped, None]  # layer 0 over base
        return _add_patches(added, kernel, cell, delta, slice(0, n_ped), n_rows, n_cols)

    added = jax.lax.fori_loop(0, n_pages, add_page, jnp.zeros((n_patch, f), jnp.float32))
    if path_cell is not None:
        ones = jnp.full((1, path_cell.shape[0]), scale[-1], jnp.float32)
        added = _add_patches(added, kernel, path_cell, ones, slice(n_layers - 1, n_layers),
                             n_rows, n_cols)
    patches = (base + added + p["patch_bias"]).reshape(1, n_rows // PATCH, n_pc, f)
    speed = jnp.asarray(speed, jnp.float32).reshape(1, 1) / SPEED_SCALE_MPS
    return jnp.concatenate([small_head(network, head).apply({"params": p[head]}, patches, speed)
                            for head in head_names(network)], axis=-1)[0]


def _add_patches(added, kernel, cells, delta, layers, n_rows: int, n_cols: int):
    """`added` f32[patches, F] plus the patch layer of what cells i32[K] add (delta f32[l, K]
    on kernel layers `layers`): each written cell's kernel rows, scatter-added to its patch.
    Cells ``n_rows * n_cols`` add nothing."""
    n_patch = added.shape[0]
    inside = cells < n_rows * n_cols
    safe = jnp.where(inside, cells, 0)
    row, col = safe // n_cols, safe % n_cols + 1  # columns padded by one on each side
    patch = (row // PATCH) * ((n_cols + 2) // PATCH) + col // PATCH
    rows_k = kernel[layers][:, row % PATCH, col % PATCH, :]  # f32[l, K, F]
    contrib = jnp.einsum("lk,lkf->kf", jnp.where(inside[None, :], delta, 0.0), rows_k)
    return added.at[jnp.where(inside, patch, n_patch)].add(contrib, mode="drop")


NETWORKS = {"paper": PaperQNetwork, "light": LightQNetwork, "small": SmallQNetwork,
            "small_safe": SafeSmallQNetwork}


def make_network(name: str, n_actions: int = 4) -> nn.Module:
    """The Q-network called `name` (a key of ``NETWORKS``)."""
    if name not in NETWORKS:
        raise ValueError(f"network: unknown network {name!r}; expected one of {list(NETWORKS)}")
    return NETWORKS[name](n_actions=n_actions)
