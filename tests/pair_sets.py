"""Integer pair sets of neighbour lists and of a brute-force minimum-image search (for exact tests)."""
import numpy as np


def brute_force_pairs(x, box, cutoff):
    """{(a, b)}: every ordered pair closer than cutoff (minimum image in the periodic box)."""
    d = x[None, :, :] - x[:, None, :]
    d -= box * np.round(d / box)
    r = np.linalg.norm(d, axis=-1)
    np.fill_diagonal(r, np.inf)
    return set(zip(*(a.tolist() for a in np.nonzero(r < cutoff))))


def listed_pairs(idx):
    """{(a, b)}: the pairs of a Dense list idx (N, M), N marking an empty slot."""
    n = idx.shape[0]
    return {(a, int(b)) for a in range(n) for b in idx[a] if b < n}
