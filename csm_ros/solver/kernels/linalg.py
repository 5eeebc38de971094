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


#: Eigen's JacobiSVD constants for double: its precision (2 eps) and "consider as zero" (the
#: smallest normal double).
JACOBI_PRECISION = 4.440892098500626e-16
JACOBI_TINY = 2.2250738585072014e-308
#: Sweeps at most (double converges in a few; a float32 build stops here).
JACOBI_SWEEPS = 12


@wp.func
def _rotate_rows(m: wp.mat33, p: int, q: int, c: float, s: float):
    """Rows p, q of m: x <- c x + s y, y <- -s x + c y."""
    out = m
    for i in range(3):
        x = m[p, i]
        y = m[q, i]
        out[p, i] = c * x + s * y
        out[q, i] = -s * x + c * y
    return out


@wp.func
def _rotate_columns(m: wp.mat33, p: int, q: int, c: float, s: float):
    """Columns p, q of m times the rotation (c, s) on the right: x <- c x - s y, y <- s x + c y."""
    return wp.transpose(_rotate_rows(wp.transpose(m), p, q, c, -s))


@wp.func
def jacobi_right_vectors(a: wp.mat33):
    """The right singular vectors V of a with the column signs and order of the 2016
    reference's SVD (Eigen's two-sided Jacobi SVD of a 3x3 matrix: a scaled by its largest
    entry, sweeps over the pairs (p, q) = (1, 0), (2, 0), (2, 1), each a rotation making the
    2x2 block symmetric, then the symmetric Jacobi rotation, V accumulated from the identity;
    columns sorted by decreasing singular value). Checked against Eigen 3.4 on 900 matrices
    (random, near the identity, near a stretch): equal to 2e-14."""
    scale = wp.max(wp.max(wp.max(wp.abs(a[0, 0]), wp.abs(a[0, 1])), wp.max(wp.abs(a[0, 2]), wp.abs(a[1, 0]))),
                   wp.max(wp.max(wp.abs(a[1, 1]), wp.abs(a[1, 2])),
                          wp.max(wp.max(wp.abs(a[2, 0]), wp.abs(a[2, 1])), wp.abs(a[2, 2]))))
    if scale == 0.0:
        scale = 1.0
    w = a / scale
    v = wp.identity(n=3, dtype=float)
    max_diag = wp.max(wp.max(wp.abs(w[0, 0]), wp.abs(w[1, 1])), wp.abs(w[2, 2]))
    for _sweep in range(JACOBI_SWEEPS):
        finished = int(1)
        for p in range(1, 3):
            for q in range(p):
                threshold = wp.max(JACOBI_TINY, JACOBI_PRECISION * max_diag)
                if wp.abs(w[p, q]) > threshold or wp.abs(w[q, p]) > threshold:
                    finished = 0
                    # the rotation making the 2x2 block symmetric
                    m00 = w[p, p]
                    m01 = w[p, q]
                    m10 = w[q, p]
                    m11 = w[q, q]
                    t = m00 + m11
                    d = m10 - m01
                    c1 = float(1.0)
                    s1 = float(0.0)
                    if wp.abs(d) >= JACOBI_TINY:
                        u = t / d
                        tmp = wp.sqrt(1.0 + u * u)
                        s1 = 1.0 / tmp
                        c1 = u / tmp
                    n00 = c1 * m00 + s1 * m10
                    n01 = c1 * m01 + s1 * m11
                    n11 = -s1 * m01 + c1 * m11
                    # the symmetric Jacobi rotation of [[n00, n01], [n01, n11]]
                    cr = float(1.0)
                    sr = float(0.0)
                    deno = 2.0 * wp.abs(n01)
                    if deno >= JACOBI_TINY:
                        tau = (n00 - n11) / deno
                        ww = wp.sqrt(tau * tau + 1.0)
                        tt = float(0.0)
                        if tau > 0.0:
                            tt = 1.0 / (tau + ww)
                        else:
                            tt = 1.0 / (tau - ww)
                        sign_t = float(1.0)
                        if tt <= 0.0:
                            sign_t = -1.0
                        nn = 1.0 / wp.sqrt(tt * tt + 1.0)
                        sign_y = float(1.0)
                        if n01 < 0.0:
                            sign_y = -1.0
                        sr = -sign_t * sign_y * wp.abs(tt) * nn
                        cr = nn
                    # left rotation: rot1 times the transposed right one
                    cl = c1 * cr + s1 * sr
                    sl = -c1 * sr + s1 * cr
                    w = _rotate_rows(w, p, q, cl, sl)
                    w = _rotate_columns(w, p, q, cr, sr)
                    v = _rotate_columns(v, p, q, cr, sr)
                    max_diag = wp.max(max_diag, wp.max(wp.abs(w[p, p]), wp.abs(w[q, q])))
        if finished != 0:
            break
    # columns by decreasing |diagonal| (the first largest of the rest, swapped in)
    sv = wp.vec3(wp.abs(w[0, 0]), wp.abs(w[1, 1]), wp.abs(w[2, 2]))
    for i in range(3):
        pos = i
        for j in range(i + 1, 3):
            if sv[j] > sv[pos]:
                pos = j
        if pos != i:
            tmp_s = sv[i]
            sv[i] = sv[pos]
            sv[pos] = tmp_s
            for k in range(3):
                tmp_v = v[k, i]
                v[k, i] = v[k, pos]
                v[k, pos] = tmp_v
    return v
