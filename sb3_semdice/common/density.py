"""
Particle (k-nearest-neighbour) density and entropy estimates, batched in torch.

Distances come from one matrix product of augmented rows (``torch.cdist``'s own formulation),
which never materialises the B x B x dim difference tensor.
"""

from __future__ import annotations

import functools
import math

import torch as th
from torch import nn

_MIN_RMS = 1e-8


@functools.cache
def _key_projection(dim: int, device: th.device) -> th.Tensor:
    # Drawn once per (dim, device), from a fixed local generator: the global random streams stay untouched.
    generator = th.Generator().manual_seed(0)
    return th.randn(dim, generator=generator, dtype=th.float64).to(device)


def row_keys(points: th.Tensor) -> th.Tensor:
    """
    One number per row that is equal for identical rows: a random projection in float64, which
    for rows that differ coincides with probability 0.

    :param points: The points, shape [N, dim].
    :return: The keys, shape [N].
    """
    return points.to(th.float64) @ _key_projection(points.shape[1], points.device)


def _squared_distances(points: th.Tensor, reference: th.Tensor) -> th.Tensor:
    """
    |p|^2 + |r|^2 - 2 p.r for every pair, shape [N, M], from one matrix product of augmented rows
    (``cdist``'s own formulation), left unclamped: rounding can leave it slightly negative. The
    search ranks these, so the clamp and the square root run on the k kept per row, not on all M.
    """
    point_norms = points.pow(2).sum(dim=1, keepdim=True)
    reference_norms = reference.pow(2).sum(dim=1, keepdim=True)
    left = th.cat([points * -2.0, point_norms, th.ones_like(point_norms)], dim=1)
    right = th.cat([reference, th.ones_like(reference_norms), reference_norms], dim=1)
    return left @ right.T


# From rows this long on, lanes with topk's partial sort (:func:`_k_smallest_in_lanes`) beat numpy's partition
# on a CPU (k = 6, one thread, the same run): 21 ms against 30 on a 4096 x 4096 matrix and 13.6 against 15.8 on
# 3072 x 3072, but 7.7 against 5.9 on 2048 x 2048.
_LANES_FROM_COLUMNS = 3072


def _k_smallest(values: th.Tensor, k: int) -> th.Tensor:
    """
    The ``k`` smallest entries of each row, ascending; ``values`` may be reordered within its rows.

    On a CPU numpy's introselect partitions each row in place, then only the ``k`` kept are sorted:
    the same floats as ``topk``'s, in a quarter of its time on rows of 256 entries and half on rows of
    1024, where ``topk`` pays per row for a heap or a partial sort. Rows of ``_LANES_FROM_COLUMNS`` or
    more search lanes instead, where they hold two lanes. A GPU's ``topk``, a dtype numpy lacks, or a
    matrix autograd tracks keep ``topk``.
    """
    columns = values.shape[1]
    on_cpu = values.device.type == "cpu" and values.dtype in (th.float32, th.float64) and not values.requires_grad
    if on_cpu and columns < _LANES_FROM_COLUMNS:
        array = values.numpy()
        array.partition(k - 1, axis=1)
        return th.from_numpy(array[:, :k]).sort(dim=1).values
    if on_cpu and columns >= 2 * _lane_length(k):
        return _k_smallest_in_lanes(values, k)
    return th.topk(values, k, dim=1, largest=False).values


def _lane_length(k: int) -> int:
    """The lanes :func:`_k_smallest_in_lanes` deals the columns into: as many as ``topk``'s partial sort needs, 64 k."""
    return 2 ** math.ceil(math.log2(64 * k))


def _k_smallest_in_lanes(values: th.Tensor, k: int) -> th.Tensor:
    """
    The ``k`` smallest entries of each row of at least two lanes' columns, ascending, as ``topk`` finds
    them but faster on a CPU. The columns are dealt into interleaved lanes, and only the k lanes with the
    smallest minima are searched, with the columns the grouping leaves over: an entry among a row's k
    smallest lies in one of those, since a lane left out has k chosen lanes whose minima are no larger
    than its own.
    """
    rows, columns = values.shape
    lanes = _lane_length(k)
    groups = columns // lanes
    grouped = values[:, : groups * lanes].view(rows, groups, lanes)
    chosen_lanes = th.topk(grouped.amin(dim=1), k, dim=1, largest=False, sorted=False).indices
    offsets = th.arange(0, groups * lanes, lanes, device=values.device)
    candidates = (chosen_lanes[:, None, :] + offsets[None, :, None]).view(rows, groups * k)
    searched = th.cat([values.gather(1, candidates), values[:, groups * lanes :]], dim=1)
    return th.topk(searched, k, dim=1, largest=False).values


def _squared_knn_among_distinct(points: th.Tensor, k: int, chunk_size: int) -> th.Tensor:
    """
    Squared distances from each point to its ``k`` nearest neighbours among the other points, its
    copies excluded. A batch drawn with replacement often holds copies: the search runs once per
    distinct point, among all the points, and each distinct point's own copies are masked by one
    write per point instead of a comparison of every pair's keys. The shapes depend on the data
    (``unique``), which costs nothing on a CPU and would synchronise a GPU.
    """
    distinct_keys, inverse = th.unique(row_keys(points), return_inverse=True)
    n_distinct = distinct_keys.numel()
    columns = th.arange(points.shape[0], device=points.device)
    representative = th.empty(n_distinct, dtype=th.long, device=points.device).scatter_(0, inverse, columns)
    distinct = points[representative]
    chunks = []
    for start in range(0, n_distinct, chunk_size):
        squared = _squared_distances(distinct[start : start + chunk_size], points)
        # Column j is a copy of distinct point inverse[j]: not a neighbour of that point's row.
        row = inverse - start
        in_chunk = (row >= 0) & (row < squared.shape[0])
        squared[row[in_chunk], columns[in_chunk]] = math.inf
        chunks.append(_k_smallest(squared, k))
    return th.cat(chunks)[inverse]


def _squared_knn(
    points: th.Tensor, reference: th.Tensor | None, k: int, chunk_size: int, exclude_duplicates: bool
) -> th.Tensor:
    """
    Squared distances to the ``k`` nearest neighbours by masking the whole distance matrix: with
    ``reference=None`` each point's own entry, or with ``exclude_duplicates`` every copy's, found
    by comparing row keys. No shape depends on the data, so a GPU never waits on the host.
    """
    keys = row_keys(points) if exclude_duplicates else None
    chunks = []
    for start in range(0, points.shape[0], chunk_size):
        squared = _squared_distances(points[start : start + chunk_size], points if reference is None else reference)
        if keys is not None:
            # In place: the distance matrix is ours, and a second B x B matrix would cost as much as the search.
            squared.masked_fill_(keys[start : start + chunk_size, None] == keys[None, :], math.inf)
        elif reference is None:
            squared.diagonal(offset=start).fill_(math.inf)
        chunks.append(_k_smallest(squared, k))
    return th.cat(chunks)


def knn_distances(
    points: th.Tensor,
    k: int,
    reference: th.Tensor | None = None,
    chunk_size: int = 4096,
    exclude_duplicates: bool = False,
) -> th.Tensor:
    """
    Euclidean distances from each point to its ``k`` nearest neighbours.

    The points are centred first: the matrix-product form of the distances, |x|^2 + |y|^2 - 2 x.y,
    cancels catastrophically when the data sit far from the origin.

    :param points: Query points, shape [N, dim].
    :param k: Number of neighbours.
    :param reference: Points to search among, shape [M, dim]. ``None`` searches among
        ``points`` themselves and excludes each point's zero distance to itself.
    :param chunk_size: Query rows per distance matrix, which bounds memory at chunk_size x M.
    :param exclude_duplicates: Only without ``reference``: exact copies of a point are not its
        neighbours either. A batch sampled with replacement holds copies, and their zero distance
        would make the density at each copy infinite. A point with fewer than ``k`` distinct others
        gets the largest distance in the sample for the missing neighbours.
    :return: Distances sorted ascending, shape [N, k].
    """
    searched = points if reference is None else reference
    if exclude_duplicates and reference is not None:
        raise ValueError("exclude_duplicates applies to a search among the points themselves (reference=None).")
    if searched.shape[0] < k + int(reference is None):
        raise ValueError(
            f"k={k} nearest neighbours need at least {k + int(reference is None)} points, got {searched.shape[0]}."
        )
    centre = searched.mean(dim=0)
    points = points - centre
    reference = None if reference is None else reference - centre
    if exclude_duplicates and points.device.type == "cpu":
        squared = _squared_knn_among_distinct(points, k, chunk_size)
    else:
        squared = _squared_knn(points, reference, k, chunk_size, exclude_duplicates)
    nearest = squared.clamp_min_(0.0).sqrt_()
    if exclude_duplicates:
        missing = th.isinf(nearest)
        return th.where(missing, nearest.masked_fill(missing, 0.0).max(), nearest)
    return nearest


def knn_log_density(
    mean_distances: th.Tensor, dim: th.Tensor | float, scale: th.Tensor | float = 1.0, shift: float = 1e-6
) -> th.Tensor:
    """
    Particle log-density, up to an additive constant: ``-dim * log(shift + r / scale)``.

    A k-NN density estimate is proportional to r^-dim, with r the distance to the
    neighbours; ``scale`` (a running RMS of r) makes ``shift`` a relative floor.

    The exponent tempers the estimate: on data that fill m < ``dim`` dimensions r scales as
    p^(-1/m), so this returns (dim / m) log p, the log of p^(dim/m). Used as SEMDICE's proposal it
    adds a novelty bonus (dim/m - 1) E[-log p] to the objective; ``dim = m`` removes it.

    :param mean_distances: Mean distance to the k nearest neighbours, shape [N].
    :param dim: Dimension of the space the distances live in (or of the manifold the points fill).
    :param scale: Distance scale.
    :param shift: Floor that keeps the log finite for duplicated points.
    :return: log-density estimates, shape [N].
    """
    return -dim * th.log(shift + mean_distances / scale)


def log_unit_ball_volume(dim: int) -> float:
    """log of the volume of the Euclidean unit ball in ``dim`` dimensions."""
    return 0.5 * dim * math.log(math.pi) - math.lgamma(0.5 * dim + 1)


def kozachenko_leonenko_log_density(kth_distances: th.Tensor, dim: int, k: int, n: int) -> th.Tensor:
    """
    Kozachenko-Leonenko log-density at each point of a sample, in the units of the distances:
    log p_i = psi(k) - psi(n) - log V_dim - dim * log eps_i, with eps_i the distance from point i
    to its k-th nearest neighbour among the others. Minus its mean is the KL entropy estimate.

    :param kth_distances: eps_i, shape [N].
    :param dim: Dimension of the space the points live in.
    :param k: Which neighbour eps_i is.
    :param n: Sample size the neighbours were found in.
    :return: The log-densities, shape [N].
    """
    return _kozachenko_leonenko_constant(dim, k, n) - dim * th.log(
        kth_distances.clamp(min=th.finfo(kth_distances.dtype).tiny)
    )


@functools.cache
def _kozachenko_leonenko_constant(dim: int, k: int, n: int) -> float:
    """psi(k) - psi(n) - log V_dim; cached, as the update asks for the same one at every step."""
    digamma = th.special.digamma
    constant = digamma(th.tensor(float(k), dtype=th.float64)) - digamma(th.tensor(float(n), dtype=th.float64))
    return float(constant) - log_unit_ball_volume(dim)


def kozachenko_leonenko_entropy(points: th.Tensor, k: int = 12) -> float:
    """
    Kozachenko-Leonenko k-NN estimate of the differential entropy (nats) of a sample.

    H = psi(N) - psi(k) + log V_dim + dim * mean_i log eps_i, with eps_i the distance
    from point i to its k-th nearest neighbour among the others.

    :param points: The sample, shape [N, dim], N > k.
    :param k: Which neighbour to use.
    :return: The entropy estimate.
    """
    points = points.double()
    n, dim = points.shape
    kth = knn_distances(points, k)[:, -1]
    return float(-kozachenko_leonenko_log_density(kth, dim, k, n).mean())


def weighted_entropy(log_weights: th.Tensor, log_density: th.Tensor) -> th.Tensor:
    """
    Entropy of the distribution q = rho * p that reweights a sample of p, from the sample alone:
    H(q) = -E_p[rho (log rho + log p)], with rho the self-normalised weights (mean 1).

    With uniform weights it is -mean(log p), so with Kozachenko-Leonenko log-densities it is
    the sample's KL entropy estimate.

    :param log_weights: Unnormalised log rho_i, shape [N].
    :param log_density: log p at each sample point, in fixed units, shape [N].
    :return: The estimate, a scalar tensor.
    """
    log_rho = th.log_softmax(log_weights, dim=0) + math.log(log_weights.shape[0])
    rho = log_rho.exp()
    # Points of weight 0 contribute 0 (rho log rho -> 0), not 0 * -inf.
    return -th.where(rho > 0, rho * (log_rho + log_density), 0.0).mean()


def effective_sample_fraction(log_weights: th.Tensor) -> th.Tensor:
    """
    Kish's effective sample size of the weights exp(log_weights), (sum w)^2 / sum w^2, as a fraction
    of the sample size: 1 for uniform weights, 1/N when one sample holds all the mass. Computed from
    the logs, so weights far beyond float range and weights of exactly 0 (log -inf) are fine.

    :param log_weights: log w_i, shape [N], not all -inf.
    :return: The fraction, a scalar tensor in [1/N, 1].
    """
    log_size = 2 * th.logsumexp(log_weights, dim=0) - th.logsumexp(2 * log_weights, dim=0)
    return th.exp(log_size - math.log(log_weights.shape[0]))


def inverse_intrinsic_dimension(distances: th.Tensor) -> th.Tensor:
    """
    Levina & Bickel's (2004) maximum-likelihood estimate of 1 / (the intrinsic dimension), averaged
    over the sample: mean_i 1/(k-1) sum_{j<k} log(r_k(i) / r_j(i)). Pooling the inverse, not m itself,
    is MacKay & Ghahramani's correction; it also pools across batches.

    Observations often fill a manifold of far fewer dimensions than they have coordinates
    (quadruped's 78 numbers move with ~16 degrees of freedom at batch scale); a k-NN density then
    scales as r^-m with m that intrinsic dimension, not the coordinate count.

    :param distances: Sorted distances to the k >= 2 nearest neighbours, shape [N, k] (``knn_distances``).
    :return: The estimate of 1/m, a scalar tensor.
    """
    if distances.shape[1] < 2:
        raise ValueError("The intrinsic dimension needs the distances to at least 2 neighbours.")
    floored = distances.clamp(min=1e-12)
    return th.log(floored[:, -1:] / floored[:, :-1]).mean()


class RunningMean(nn.Module):
    """
    Running mean of a stream of values, kept on the device.

    It lives in the policy's state dict, so a saved model resumes with it, and it is
    updated without a host synchronisation.

    :param initial: The value before the first update.
    """

    mean: th.Tensor
    count: th.Tensor

    def __init__(self, initial: float = 0.0) -> None:
        super().__init__()
        self.register_buffer("mean", th.full((), float(initial)))
        self.register_buffer("count", th.zeros(()))

    @th.no_grad()
    def update(self, values: th.Tensor) -> None:
        """Fold a batch of values into the running mean."""
        total = self.count + values.numel()
        self.mean.mul_(self.count / total).add_(values.sum() / total)
        self.count.copy_(total)


class RunningRMS(RunningMean):
    """Running root-mean-square of a stream of non-negative values (a running mean of their squares)."""

    def __init__(self) -> None:
        super().__init__(initial=1.0)

    def update(self, values: th.Tensor) -> None:
        """Fold a batch of values into the running mean of squares."""
        super().update(values.pow(2))

    @property
    def rms(self) -> th.Tensor:
        """The running RMS, floored so that dividing by it stays finite when every value so far was 0."""
        return self.mean.sqrt().clamp(min=_MIN_RMS)


class RunningStd(nn.Module):
    """
    Running per-dimension standard deviation of a stream of vectors, kept on the device
    (Chan et al.'s parallel update of mean and variance, no host synchronisation).

    Dividing by it before a k-NN search weighs every dimension alike, instead of letting the
    dimensions with the largest raw spread (joint velocities, say) decide every distance.

    :param dim: Size of the vectors.
    """

    mean: th.Tensor
    var: th.Tensor
    count: th.Tensor

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", th.zeros(dim))
        self.register_buffer("var", th.ones(dim))
        self.register_buffer("count", th.zeros(()))

    @th.no_grad()
    def update(self, values: th.Tensor) -> None:
        """Fold a batch of vectors, shape [N, dim], into the running mean and variance."""
        batch_count = values.shape[0]
        batch_mean = values.mean(dim=0)
        batch_var = values.var(dim=0, unbiased=False)
        total = self.count + batch_count
        delta = batch_mean - self.mean
        between_batches = delta.pow(2) * (self.count * batch_count / total**2)
        self.var.mul_(self.count / total).add_(batch_var * (batch_count / total) + between_batches)
        self.mean.add_(delta * (batch_count / total))
        self.count.copy_(total)

    @property
    def std(self) -> th.Tensor:
        """The running standard deviation, floored so that constant dimensions do not divide by 0."""
        return self.var.sqrt().clamp(min=_MIN_RMS)

    def standardize(self, values: th.Tensor) -> th.Tensor:
        """Fold a batch of vectors into the statistics, then divide each dimension by its running std."""
        self.update(values)
        return values / self.std
