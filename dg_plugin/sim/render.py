"""Vectorised ray casting of a street scene: z-buffered boxes and the ground plane.

Per view: every box is clipped to the camera's near plane and projected to a pixel rectangle,
and only the rays of that rectangle are intersected with it: all (pixel, box) pairs of all
rectangles go through one vectorised slab test in the box's frame, then a z-buffer
(``np.minimum.at``) keeps the nearest hit. Rays are ``K^-1 (u, v, 1)``,
so the ray parameter of a hit is its z-depth. Shading is deferred: once the nearest surface of
every pixel is known, hit points are moved into the frame of their box, texture coordinates are
the hit's position on its face in metres (so textures stick to moving objects) and textures are
sampled trilinearly from mip pyramids. Pixel (u, v) has its centre at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from dg_plugin.sim.scene import ROAD, SIDEWALK, SKY, Scene, rot_z
from dg_plugin.sim.textures import sample_texture, texture_bank

NEAR = 0.05  # metres; hits closer than this to the camera centre plane are ignored
_SUN = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
_AMBIENT, _DIFFUSE = 0.55, 0.45
_U_AXIS = np.array([1, 0, 0])  # texture u / v axes of a face, by the face's normal axis
_V_AXIS = np.array([2, 2, 1])
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                   if bin(a ^ b).count("1") == 1])  # the 12 edges of a box's corner cube
_CORNER_SIGNS = np.array([[(k >> 2) & 1, (k >> 1) & 1, k & 1] for k in range(8)]) * 2.0 - 1.0


@dataclass(frozen=True)
class BoxTable:
    """Every box of a scene, static and dynamic, flattened into arrays of length B.

    ``owner`` is the index of the scene object a box belongs to (-1: static world);
    ``local_center`` / ``local_yaw`` are in the owner's frame.
    """

    half_size: np.ndarray  # (B, 3)
    cls: np.ndarray  # (B,)
    instance: np.ndarray  # (B,) int32
    owner: np.ndarray  # (B,)
    local_center: np.ndarray  # (B, 3)
    local_yaw: np.ndarray  # (B,)
    texture: np.ndarray  # (B,)
    texels_per_metre: np.ndarray  # (B,) float32
    brightness: np.ndarray  # (B,) float32
    contrast: np.ndarray  # (B,) float32
    face_offsets: np.ndarray  # (B, 6, 2) float32


def build_box_table(scene: Scene) -> BoxTable:
    """Flatten the static boxes and the boxes of every object."""
    entries = [(box, -1, 0) for box in scene.static_boxes]
    for k, obj in enumerate(scene.objects):
        entries += [(box, k, obj.id) for box in obj.boxes]
    boxes = [e[0] for e in entries]
    return BoxTable(
        half_size=np.array([b.half_size for b in boxes], np.float64).reshape(-1, 3),
        cls=np.array([b.cls for b in boxes], np.uint8),
        instance=np.array([e[2] for e in entries], np.int32),
        owner=np.array([e[1] for e in entries], np.int64),
        local_center=np.array([b.center for b in boxes], np.float64).reshape(-1, 3),
        local_yaw=np.array([b.yaw for b in boxes], np.float64),
        texture=np.array([b.appearance.texture for b in boxes], np.int64),
        texels_per_metre=np.array([b.appearance.texels_per_metre for b in boxes], np.float32),
        brightness=np.array([b.appearance.brightness for b in boxes], np.float32),
        contrast=np.array([b.appearance.contrast for b in boxes], np.float32),
        face_offsets=np.array([b.appearance.face_offsets for b in boxes],
                              np.float32).reshape(-1, 6, 2))


def object_poses(scene: Scene, t: float) -> list[np.ndarray]:
    """(4, 4) object-to-world of every scene object at time t, in ``scene.objects`` order."""
    return [obj.motion.pose(t) for obj in scene.objects]


def box_poses(table: BoxTable, poses: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """World centres ``(B, 3)`` and rotations ``(B, 3, 3)`` of all boxes given object poses."""
    centers = table.local_center.copy()
    rotations = np.stack([rot_z(yaw) for yaw in table.local_yaw]) if len(centers) else \
        np.zeros((0, 3, 3))
    for b in np.nonzero(table.owner >= 0)[0]:
        pose = poses[table.owner[b]]
        centers[b] = pose[:3, :3] @ centers[b] + pose[:3, 3]
        rotations[b] = pose[:3, :3] @ rotations[b]
    return centers, rotations


@lru_cache(maxsize=8)
def _ray_grid(width: int, height: int, fx: float, fy: float, cx: float,
              cy: float) -> tuple[np.ndarray, np.ndarray]:
    return ((np.arange(width) - cx) / fx).astype(np.float32), \
        ((np.arange(height) - cy) / fy).astype(np.float32)


def _screen_rects(corners_cam: np.ndarray, K: np.ndarray, width: int,
                  height: int) -> np.ndarray:
    """Pixel rectangles ``(B, 4)`` = (x0, x1, y0, y1), end-exclusive, of boxes clipped to NEAR.

    The projection of a convex solid clipped by the near plane is the hull of its corners in
    front of the plane and of its edges' crossings with it, so their bounds are exact.
    """
    z = corners_cam[..., 2]
    p, q = corners_cam[:, _EDGES[:, 0]], corners_cam[:, _EDGES[:, 1]]
    zp, zq = p[..., 2], q[..., 2]
    crossing = (zp - NEAR) * (zq - NEAR) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(crossing, (NEAR - zp) / (zq - zp), 0.0)
    points = np.concatenate([corners_cam, p + s[..., None] * (q - p)], 1)
    valid = np.concatenate([z >= NEAR, crossing], 1)
    depth = np.where(valid, points[..., 2], 1.0)
    u = K[0, 0] * points[..., 0] / depth + K[0, 2]
    v = K[1, 1] * points[..., 1] / depth + K[1, 2]
    rects = np.stack([np.where(valid, u, np.inf).min(1), np.where(valid, u, -np.inf).max(1),
                      np.where(valid, v, np.inf).min(1), np.where(valid, v, -np.inf).max(1)], 1)
    rects[:, [0, 2]] = np.floor(rects[:, [0, 2]]) - 1
    rects[:, [1, 3]] = np.ceil(rects[:, [1, 3]]) + 2
    rects[:, :2] = np.clip(rects[:, :2], 0, width)
    rects[:, 2:] = np.clip(rects[:, 2:], 0, height)
    return np.nan_to_num(rects, posinf=0, neginf=0).astype(np.int64)


@lru_cache(maxsize=8)
def _pixel_rays(width: int, height: int, fx: float, fy: float, cx: float,
                cy: float) -> tuple[np.ndarray, np.ndarray]:
    """Rays ``(H*W, 3)`` = K^-1 (u, v, 1) of all pixels, row-major, and their norms."""
    xs, ys = _ray_grid(width, height, fx, fy, cx, cy)
    rays = np.stack([np.tile(xs, height), np.repeat(ys, width),
                     np.ones(width * height, np.float32)], 1)
    return rays, np.linalg.norm(rays, axis=1)


def _cast_boxes(rects: np.ndarray, boxes: np.ndarray, R_bc: np.ndarray, origin: np.ndarray,
                half: np.ndarray, xs: np.ndarray, ys: np.ndarray,
                width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slab test of every (pixel, box) pair with the pixel inside the box's rectangle.

    Returns the flat pixel index, z-depth and box index of every hit, one entry per pair.
    """
    widths = rects[:, 1] - rects[:, 0]
    counts = widths * (rects[:, 3] - rects[:, 2])
    owner = np.repeat(np.arange(len(boxes)), counts)
    offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    row, col = np.divmod(offset, widths[owner])
    x = (rects[owner, 0] + col).astype(np.int64)
    y = (rects[owner, 2] + row).astype(np.int64)
    box = boxes[owner]
    dx, dy = xs[x], ys[y]
    M = R_bc.reshape(-1, 9)[box]
    o, h = origin[box], half[box]
    t_near = np.full(len(box), -np.inf, np.float32)
    t_far = np.full(len(box), np.inf, np.float32)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for a in range(3):
            inverse = 1.0 / (M[:, 3 * a] * dx + M[:, 3 * a + 1] * dy + M[:, 3 * a + 2])
            t1 = (-h[:, a] - o[:, a]) * inverse
            t2 = (h[:, a] - o[:, a]) * inverse
            t_near = np.maximum(t_near, np.minimum(t1, t2))
            t_far = np.minimum(t_far, np.maximum(t1, t2))
        hit = np.nonzero((t_near <= t_far) & (t_near > NEAR))[0]
    return y[hit] * width + x[hit], t_near[hit], box[hit].astype(np.int32)


@dataclass(frozen=True)
class View:
    """One rendered view before exposure and noise.

    Attributes:
        radiance: (H, W) float32 in about [0, 1].
        depth: (H, W) float32 z-depth, inf where the ray hits nothing.
        semantic: (H, W) uint8 class (:data:`dg_plugin.sim.scene.CLASSES`).
        instance: (H, W) int32, 0 for the static world.
    """

    radiance: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray


def render_view(scene: Scene, table: BoxTable, centers: np.ndarray, rotations: np.ndarray,
                T_world_cam: np.ndarray, K: np.ndarray, image_size: tuple[int, int]) -> View:
    """Ray-cast one pinhole view.

    Args:
        scene: the scene (ground layout, appearance, ``config.max_depth``).
        table: its boxes (:func:`build_box_table`).
        centers, rotations: box poses at the view's time (:func:`box_poses`).
        T_world_cam: (4, 4) camera-to-world, OpenCV axes.
        K: (3, 3) intrinsics.
        image_size: (W, H).
    """
    width, height = image_size
    cfg = scene.config
    xs, ys = _ray_grid(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    R_wc, cam = T_world_cam[:3, :3], T_world_cam[:3, 3]
    depth = np.full((height, width), np.inf, np.float32)
    index = np.full((height, width), -1, np.int32)  # -1 sky, B ground, else a box

    # Ground plane z = 0.
    dz = R_wc[2, 0] * xs[None, :] + R_wc[2, 1] * ys[:, None] + np.float32(R_wc[2, 2])
    with np.errstate(divide="ignore"):
        t_ground = np.where(dz < -1e-6, -cam[2] / dz, np.inf).astype(np.float32)
    ground = t_ground < cfg.max_depth
    depth[ground] = t_ground[ground]
    num_boxes = len(table.cls)
    index[ground] = num_boxes

    # Boxes: camera centre and ray directions in each box's frame.
    R_bc = np.einsum("bji,jk->bik", rotations, R_wc).astype(np.float32)  # R_b^T R_wc
    origin = np.einsum("bji,bj->bi", rotations, cam[None] - centers).astype(np.float32)
    half = table.half_size.astype(np.float32)
    corners_world = centers[:, None] + np.einsum("bij,bkj->bki", rotations,
                                                 _CORNER_SIGNS[None] * table.half_size[:, None])
    corners_cam = (corners_world - cam) @ R_wc
    rects = _screen_rects(corners_cam, K, width, height)
    distance = np.linalg.norm(centers - cam, axis=1) - np.linalg.norm(table.half_size, axis=1)
    visible = np.nonzero((rects[:, 1] > rects[:, 0]) & (rects[:, 3] > rects[:, 2])
                         & (distance < cfg.max_depth))[0]
    box_pixels, box_depth, box_index = _cast_boxes(rects[visible], visible, R_bc, origin, half,
                                                   xs, ys, width)
    flat_depth, flat_index = depth.ravel(), index.ravel()
    np.minimum.at(flat_depth, box_pixels, box_depth)
    nearest = box_depth == flat_depth[box_pixels]  # exact ties (shared faces) are rare
    flat_index[box_pixels[nearest]] = box_index[nearest]

    radiance = np.empty((height, width), np.float32)
    semantic = np.zeros((height, width), np.uint8)
    instance = np.zeros((height, width), np.int32)
    rows = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None]
    sky = index < 0
    radiance[sky] = np.broadcast_to(0.92 - 0.12 * rows, (height, width))[sky]

    pixels = np.nonzero(flat_index >= 0)[0]
    all_rays, all_norms = _pixel_rays(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    rays, ray_norm = all_rays[pixels], all_norms[pixels]
    footprint = flat_depth[pixels] * ray_norm / np.float32(K[0, 0])  # metres per pixel, head-on
    values = np.empty(len(pixels), np.float32)
    classes = np.empty(len(pixels), np.uint8)
    ids = np.zeros(len(pixels), np.int32)
    bank = texture_bank()

    on_ground = flat_index[pixels] == num_boxes
    g = np.nonzero(on_ground)[0]
    values[g], classes[g] = _shade_ground(scene, cam, (rays[g] @ R_wc.T.astype(np.float32)),
                                          flat_depth[pixels[g]], ray_norm[g], footprint[g], bank)

    k = np.nonzero(~on_ground)[0]
    b = flat_index[pixels[k]]
    M = R_bc.reshape(-1, 9)[b]
    d_local = M[:, 0::3] * rays[k, :1] + M[:, 1::3] * rays[k, 1:2] + M[:, 2::3]
    hit = origin[b] + flat_depth[pixels[k], None] * d_local
    ratio = np.abs(hit) / half[b]
    axis = np.argmax(ratio, 1)
    n = np.arange(len(k))
    positive = hit[n, axis] > 0
    face = axis * 2 + positive
    u_axis, v_axis = _U_AXIS[axis], _V_AXIS[axis]
    u_m = hit[n, u_axis] + half[b, u_axis]
    v_m = half[b, v_axis] - hit[n, v_axis]
    texels = table.texels_per_metre[b]
    offsets = table.face_offsets[b, face]
    cosine = np.abs(d_local[n, axis]) / ray_norm[k]
    lod = np.log2(np.maximum(footprint[k] * texels / np.sqrt(np.maximum(cosine, 0.05)), 1e-6))
    tex = table.texture[b]
    sampled = np.empty(len(k), np.float32)
    for tid in np.nonzero(np.bincount(tex, minlength=1))[0]:
        sel = np.nonzero(tex == tid)[0]
        sampled[sel] = sample_texture(bank[tid], u_m[sel] * texels[sel] + offsets[sel, 0],
                                      v_m[sel] * texels[sel] + offsets[sel, 1], lod[sel])
    # Lambertian shading per face: the face normal is +-column `axis` of the box rotation.
    sun_local = np.einsum("bji,j->bi", rotations, _SUN).astype(np.float32)
    facing = sun_local[b, axis] * np.where(positive, 1.0, -1.0).astype(np.float32)
    shade = _AMBIENT + _DIFFUSE * np.maximum(facing, 0.0)
    values[k] = shade * (table.brightness[b] + table.contrast[b] * sampled)
    classes[k] = table.cls[b]
    ids[k] = table.instance[b]

    radiance.ravel()[pixels] = values
    semantic.ravel()[pixels] = classes
    instance.ravel()[pixels] = ids
    semantic[sky] = SKY
    return View(radiance, depth, semantic, instance)


def _soft_band(distance: np.ndarray, half_width: float, footprint: np.ndarray) -> np.ndarray:
    """Pixel coverage of a band |distance| < half_width, box-filtered over the footprint."""
    return np.clip((half_width - np.abs(distance)) / footprint + 0.5, 0.0, 1.0)


def _shade_ground(scene: Scene, cam: np.ndarray, rays_world: np.ndarray, depth: np.ndarray,
                  ray_norm: np.ndarray, footprint: np.ndarray,
                  bank: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Road (asphalt and lane markings) and sidewalks: grey values and classes of ground hits."""
    cfg = scene.config
    x = cam[0] + depth * rays_world[:, 0]
    y = cam[1] + depth * rays_world[:, 1]
    cosine = np.maximum(np.abs(rays_world[:, 2]) / ray_norm, 0.02)
    along = footprint / cosine  # footprint along the viewing direction, metres
    in_cross = np.zeros(len(x), bool)
    for xc in scene.intersections:
        in_cross |= np.abs(x - xc) < scene.cross_half_width
    road = (np.abs(y) < cfg.road_half_width) | in_cross
    classes = np.where(road, ROAD, SIDEWALK).astype(np.uint8)
    values = np.empty(len(x), np.float32)
    for mask, app in ((road, scene.road_appearance), (~road, scene.sidewalk_appearance)):
        sel = np.nonzero(mask)[0]
        texels = app.texels_per_metre
        lod = np.log2(np.maximum(footprint[sel] * texels / np.sqrt(cosine[sel]), 1e-6))
        sampled = sample_texture(bank[app.texture], x[sel] * texels + app.face_offsets[5, 0],
                                 y[sel] * texels + app.face_offsets[5, 1], lod)
        values[sel] = app.brightness + app.contrast * sampled
    # Lane markings: solid centre and edge lines, dashed lane dividers (3 m on, 3 m off).
    lane = cfg.lane_width
    lateral = np.maximum(footprint, 1e-3)
    nearest = np.clip(np.rint(y / lane), -2, 2)  # lines at y = k * lane, |k| <= 2
    marking = _soft_band(y - nearest * lane, 0.075, lateral)
    dashed = np.abs(nearest) == 1
    marking[dashed] *= _soft_band(np.mod(x[dashed], 6.0) - 1.5, 1.5,
                                  np.maximum(along[dashed], 1e-3))
    marking[~road | in_cross] = 0.0
    values = values + marking * (0.85 - values)
    shade = _AMBIENT + _DIFFUSE * _SUN[2]
    return (shade * values).astype(np.float32), classes


__all__ = ["BoxTable", "View", "build_box_table", "object_poses", "box_poses", "render_view"]
