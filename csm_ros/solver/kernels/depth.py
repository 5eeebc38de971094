"""The virtual depth camera: particles rendered as spheres into a depth image (`sensors/depth.py`).

A pinhole camera in the optical-frame convention (z forward, x right, y down): a point c [m] in
the camera frame projects to the pixel u = fx c.x / c.z + cx, v = fy c.y / c.z + cy, pixel
centres at integer (u, v) (the ROS CameraInfo / OpenCV convention). Pixel (i, j) looks along the
ray d = ((i - cx) / fx, (j - cy) / fy, 1).

1. `depth_clear`: every pixel's key to `EMPTY_KEY`;
2. `depth_splat` (one thread per particle): the particle is a sphere of its radius; for each
   pixel of its projected bounding box, the ray-sphere test gives the first intersection t d,
   whose depth is t (d.z = 1: the z of the sphere *surface* along the ray, not the centre's).
   A depth in [near, far] becomes an integer key, monotonic in the depth, and the pixel keeps
   the nearest sphere with an atomic min on the key;
3. `depth_resolve` (one thread per pixel): the key back to a depth [m] (NaN where no sphere
   was hit) and, for the organized cloud, the point t d in the camera frame (NaN where empty).

Keys quantise [near, far] into `KEY_STEPS` steps (far - near = 100 m: steps of 0.1 um); the
depth read back from a key is exact to float32 round-off of far - near (6 um for 100 m).
"""

import warp as wp

from .active import PARTICLES

#: Key of a pixel no sphere covers (the int32 maximum).
EMPTY_KEY = wp.constant(2147483647)
#: Number of depth steps in [near, far] (keys 0 .. KEY_STEPS, below `EMPTY_KEY`).
KEY_STEPS = wp.constant(1073741824)


@wp.struct
class PinholeCamera:
    """A camera pose and intrinsics. `rotation`: world -> optical frame (c = rotation (p -
    position)); `position` [m]: optical centre in the world; fx, fy [px]: focal lengths; cx, cy
    [px]: principal point; width, height [px]; near, far [m]: the depth range kept."""

    rotation: wp.mat33
    position: wp.vec3
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    near: float
    far: float


@wp.func
def pixel_ray(cam: PinholeCamera, i: int, j: int):
    """The ray of pixel (i, j) in the camera frame, scaled to optical z = 1."""
    return wp.vec3((float(i) - cam.cx) / cam.fx, (float(j) - cam.cy) / cam.fy, 1.0)


@wp.func
def ray_sphere_depth(cam: PinholeCamera, i: int, j: int, c: wp.vec3, r: float):
    """Depth [m] (optical z) of the first intersection of pixel (i, j)'s ray with the sphere of
    centre c (camera frame) and radius r; -1 when the ray misses it."""
    d = pixel_ray(cam, i, j)
    a = wp.dot(d, d)
    b = wp.dot(d, c)
    disc = b * b - a * (wp.dot(c, c) - r * r)
    if disc < 0.0:
        return -1.0
    return (b - wp.sqrt(disc)) / a


@wp.kernel
def depth_clear(keys: wp.array(dtype=int)):
    keys[wp.tid()] = EMPTY_KEY


@wp.kernel
def depth_splat(
    cam: PinholeCamera,
    particle_radius: wp.array(dtype=float),
    active: wp.array(dtype=int),
    x: wp.array(dtype=wp.vec3),
    # output
    keys: wp.array(dtype=int),
):
    """Splat particle p (a sphere of radius `particle_radius[p]` [m] at x[p] [m]) into `keys`
    [height * width] (row-major: pixel (i, j) at j * width + i): the atomic min of the depth key
    over the pixels its sphere covers. Spheres that reach behind the camera (c.z <= r) are
    skipped."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    c = cam.rotation * (x[p] - cam.position)
    r = particle_radius[p]
    if c[2] <= r or c[2] - r > cam.far or c[2] + r < cam.near:
        return
    # the projection's bounding box: x / z over the sphere's box, z in [c.z - r, c.z + r] > 0
    zn = c[2] - r
    zf = c[2] + r
    u0 = cam.cx + cam.fx * wp.min((c[0] - r) / zn, (c[0] - r) / zf)
    u1 = cam.cx + cam.fx * wp.max((c[0] + r) / zn, (c[0] + r) / zf)
    v0 = cam.cy + cam.fy * wp.min((c[1] - r) / zn, (c[1] - r) / zf)
    v1 = cam.cy + cam.fy * wp.max((c[1] + r) / zn, (c[1] + r) / zf)
    if u1 < 0.0 or v1 < 0.0 or u0 > float(cam.width - 1) or v0 > float(cam.height - 1):
        return
    i0 = wp.max(int(wp.ceil(u0)), 0)
    i1 = wp.min(int(wp.floor(u1)), cam.width - 1)
    j0 = wp.max(int(wp.ceil(v0)), 0)
    j1 = wp.min(int(wp.floor(v1)), cam.height - 1)
    scale = float(KEY_STEPS) / (cam.far - cam.near)
    for j in range(j0, j1 + 1):
        for i in range(i0, i1 + 1):
            t = ray_sphere_depth(cam, i, j, c, r)
            if t >= cam.near and t <= cam.far:
                key = wp.min(int((t - cam.near) * scale), int(KEY_STEPS))
                wp.atomic_min(keys, j * cam.width + i, key)


@wp.kernel
def depth_resolve(
    cam: PinholeCamera,
    keys: wp.array(dtype=int),
    # outputs
    depth: wp.array(dtype=float),
    points: wp.array(dtype=wp.vec3),
):
    """Pixel k = j * width + i: depth[k] [m] (NaN where empty) and points[k], the surface point
    (depth * ray) [m] in the camera frame (NaN where empty; `points` may have length 0: not
    written)."""
    k = wp.tid()
    key = keys[k]
    nan = float(wp.nan)
    z = nan
    if key != EMPTY_KEY:
        z = cam.near + (float(key) + 0.5) * (cam.far - cam.near) / float(KEY_STEPS)
    depth[k] = z
    if points.shape[0] > k:
        if key == EMPTY_KEY:
            points[k] = wp.vec3(nan, nan, nan)
        else:
            points[k] = pixel_ray(cam, k % cam.width, k / cam.width) * z
