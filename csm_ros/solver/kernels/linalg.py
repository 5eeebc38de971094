"""3x3 linear algebra used by every stage (Warp functions, float32).

The polar decomposition runs `wp.svd3` on a Frobenius-normalised copy of the matrix:
float32 `svd3` loses accuracy for small-magnitude matrices, and A_pq of a small cluster has
entries of order mass x length^2 (1e-5 and below in the reference scenes).
"""

import warp as wp


@wp.func
def signed_svd(a: wp.mat33):
    """Signed SVD a = U diag(sigma) V^T with U, V proper rotations.

    sigma is sorted by magnitude (sigma0 >= sigma1 >= |sigma2|); an inverted matrix
    (det < 0) has a negative sigma2. Returns (U, sigma, V).
    """
    scale = wp.sqrt(wp.ddot(a, a))
    u = wp.identity(n=3, dtype=float)
    v = wp.identity(n=3, dtype=float)
    sigma = wp.vec3(0.0)
    if scale > 0.0:
        wp.svd3(a / scale, u, sigma, v)
        sigma = sigma * scale
    return u, sigma, v


@wp.func
def polar_rotation(a: wp.mat33):
    """Rotation R of the polar decomposition a = R S (S symmetric; det R = +1, so an inverted
    a gives the nearest proper rotation). For a = A_pq it is the rotation that best matches the
    rest shape (min sum mu |R q - p|^2), whose goal forces are torque-free."""
    u, sigma, v = signed_svd(a)
    return u @ wp.transpose(v)


@wp.func
def safe_inverse(a: wp.mat33):
    """Inverse of a well-conditioned 3x3 matrix (plastic deformation, det > 0)."""
    d = wp.determinant(a)
    if wp.abs(d) < 1.0e-20:
        return wp.identity(n=3, dtype=float)
    return wp.inverse(a)
