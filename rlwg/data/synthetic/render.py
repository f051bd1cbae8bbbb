"""Batched analytic ray casting of a :class:`Scene`: RGB and exact z-depth for any poses and intrinsics.

Every pixel of every frame is one ray ``o + s d`` with ``d = R K^-1 (u, v, 1)``; since ``d`` has unit
z in the camera frame, the ray parameter ``s`` of the first hit *is* the z-depth. Each primitive kind
(boxes, cylinders, spheres) is intersected with every ray at once as a ``(T, HW, P_kind)`` tensor, no
loops over pixels or primitives, so the same code runs on CPU or CUDA. Sky pixels get depth ``inf``
(invalid, docs/conventions.md).
"""

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from rlwg.data.synthetic.scene import Scene
from rlwg.data.synthetic.textures import shade_albedo, value_noise
from rlwg.geometry import euler_to_matrix

_EPS = 1e-4  # nearest admissible hit, metres along the ray's z
_MAX_RAYS_CPU = 1 << 16  # rays per chunk on a CPU (see render)
_MAX_RAYS_CUDA = 1 << 23  # on CUDA: only a memory cap


def render(
    scene: Scene, R: Tensor, t: Tensor, K: Tensor, H: int, W: int, ssaa: int = 1
) -> tuple[Tensor, Tensor]:
    """Render ``scene`` from camera poses ``T_0t = (R (T, 3, 3), t (T, 3))`` (camera -> world = camera 0).

    ``K``: ``(3, 3)`` or per-frame ``(T, 3, 3)``. ``ssaa``: supersampling factor per axis (anti-aliased
    colour; the depth stays the exact depth at each pixel centre). Returns ``rgb (T, 3, H, W)`` in
    [0, 1] and ``depth (T, H, W)`` z-depth in metres (``inf`` for sky). Runs on ``R``'s device.
    Single poses ``(3, 3), (3,)`` give ``(3, H, W), (H, W)``.
    """
    single = R.dim() == 2
    if single:
        R, t = R[None], t[None]
    if R.dim() != 3 or R.shape[-2:] != (3, 3) or t.shape != (R.shape[0], 3):
        raise ValueError(f"expected R (T, 3, 3) and t (T, 3), got {tuple(R.shape)} and {tuple(t.shape)}")
    if K.shape not in ((3, 3), (R.shape[0], 3, 3)):
        raise ValueError(f"K must be (3, 3) or (T, 3, 3) with T = {R.shape[0]}, got {tuple(K.shape)}")
    if int(ssaa) != ssaa or ssaa < 1 or H < 1 or W < 1:
        raise ValueError(f"need integer ssaa >= 1 and H, W >= 1, got ssaa={ssaa}, H={H}, W={W}")
    device = R.device
    scene = scene.to(device)
    R, t, K = R.float(), t.float(), K.to(device=device, dtype=torch.float32)
    K = K.expand(R.shape[0], 3, 3)
    # Frames are rendered in chunks of at most ~max_rays rays: on a CPU, intermediates of that size
    # stay in cache (a 128 x 128 clip renders ~15 % faster in 4-frame chunks than in one piece); on
    # CUDA the bound only caps memory.
    max_rays = _MAX_RAYS_CUDA if device.type == "cuda" else _MAX_RAYS_CPU
    T, rays = R.shape[0], H * W * int(ssaa) ** 2
    n_chunks = max(1, math.ceil(T * rays / max_rays))
    step = math.ceil(T / n_chunks)
    parts = [
        _render_ssaa(scene, R[i : i + step], t[i : i + step], K[i : i + step], H, W, int(ssaa))
        for i in range(0, T, step)
    ]
    rgb = torch.cat([p[0] for p in parts])  # (T, 3, H, W)
    depth = torch.cat([p[1] for p in parts])  # (T, H, W)
    if single:
        return rgb[0], depth[0]
    return rgb, depth


def _render_ssaa(
    scene: Scene, R: Tensor, t: Tensor, K: Tensor, H: int, W: int, s: int
) -> tuple[Tensor, Tensor]:
    """Colour averaged over ``s x s`` sub-pixels, depth exactly at the pixel centres."""
    if s == 1:
        return _render(scene, R, t, K, H, W)
    # Sub-pixel k of pixel j sits at j + (k + 0.5) / s - 0.5: scale K about the pixel-corner origin.
    Ks = K.clone()
    Ks[..., :2, :] *= s
    Ks[..., 0, 2] += (s - 1) / 2
    Ks[..., 1, 2] += (s - 1) / 2
    rgb_s, depth_s = _render(scene, R, t, Ks, H * s, W * s)
    rgb = F.avg_pool2d(rgb_s, s)  # (T, 3, H, W)
    if s % 2 == 1:
        return rgb, depth_s[:, s // 2 :: s, s // 2 :: s]  # (T, H, W) the centre sub-pixel is the pixel centre
    o, d, R_l = _rays(scene, R, t, K, H, W)
    return rgb, _trace(scene, o, d, _visible(scene, o, R_l, K, H, W))[0].reshape(-1, H, W)  # (T, H, W)


def _rays(scene: Scene, R: Tensor, t: Tensor, K: Tensor, H: int, W: int) -> tuple[Tensor, Tensor, Tensor]:
    """Ray origins ``(T, 3)``, directions ``(T, HW, 3)`` (unit z in the camera frame) and the
    camera -> layout rotations ``(T, 3, 3)``, all in the layout frame."""
    v, u = torch.meshgrid(
        torch.arange(H, device=R.device, dtype=torch.float32),
        torch.arange(W, device=R.device, dtype=torch.float32),
        indexing="ij",
    )
    u, v = u.reshape(-1), v.reshape(-1)  # (HW,)
    fx, fy, cx, cy = K[..., 0, 0, None], K[..., 1, 1, None], K[..., 0, 2, None], K[..., 1, 2, None]
    x, y = (u - cx) / fx, (v - cy) / fy  # (HW,) or (T, HW)
    d_cam = torch.stack(torch.broadcast_tensors(x, y, torch.ones_like(x)), dim=-1)  # (..., HW, 3)
    yaw = torch.tensor(scene.layout_yaw, device=R.device)
    Ry_t = euler_to_matrix(torch.zeros_like(yaw), torch.zeros_like(yaw), yaw).transpose(0, 1)  # (3, 3)
    R_l = Ry_t @ R  # (T, 3, 3) camera -> layout
    o = t @ Ry_t.transpose(0, 1)  # (T, 3)
    d = d_cam @ R_l.transpose(1, 2)  # (T, HW, 3)
    return o, d, R_l


def _visible(
    scene: Scene, o: Tensor, R_l: Tensor, K: Tensor, H: int, W: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Which boxes, cylinders and spheres some frame can see: bounding spheres against the view frusta.

    Conservative (a kept primitive may still be off-screen), so culling never changes a pixel; it only
    spares the ray-primitive tests of everything behind or beside every camera.
    """
    h = scene.ground_y
    cyl_mid = torch.stack(
        [scene.cyl_center[:, 0], (scene.cyl_top + h) / 2, scene.cyl_center[:, 2]], dim=-1
    )  # (C, 3)
    centers = torch.cat([scene.box_center, cyl_mid, scene.sph_center])  # (P', 3)
    radii = torch.cat(
        [
            scene.box_half.norm(dim=-1),
            torch.hypot(scene.cyl_radius, (h - scene.cyl_top) / 2),
            scene.sph_radius,
        ]
    )  # (P',)
    pc = (centers[None] - o[:, None]) @ R_l  # (T, P', 3) camera frame
    K = K.expand(R_l.shape[0], 3, 3)
    fx, fy, cx, cy = (K[:, i, j, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))  # (T, 1)
    r = radii[None] + 1e-3  # (1, P')
    ok = pc[..., 2] > -r  # (T, P')
    # the four side planes through the image borders, u in [-0.5, W - 0.5] and v in [-0.5, H - 0.5]
    for axis, f, c, lo, hi in ((0, fx, cx, -0.5, W - 0.5), (1, fy, cy, -0.5, H - 0.5)):
        for slope, sign in (((lo - c) / f, -1.0), ((hi - c) / f, 1.0)):
            dist = sign * (pc[..., axis] - slope * pc[..., 2]) / torch.sqrt(1 + slope * slope)  # (T, P')
            ok &= dist < r
    ok = ok.any(0)  # (P',)
    M, C = len(scene.box_mat), len(scene.cyl_mat)
    return ok[:M], ok[M : M + C], ok[M + C :]


def _trace(scene: Scene, o: Tensor, d: Tensor, visible=None) -> tuple[Tensor, Tensor]:
    """First hits: ray parameter ``(T, HW)`` (``inf`` = sky) and primitive index ``(T, HW)``.

    Primitive indices: 0 ground, then boxes, cylinders, spheres in the scene's order. ``visible``:
    masks from :func:`_visible`; primitives outside them are not tested.
    """
    inf = torch.tensor(float("inf"), device=d.device)
    h = scene.ground_y
    M, C = len(scene.box_mat), len(scene.cyl_mat)
    keep_box, keep_cyl, keep_sph = visible if visible is not None else (None, None, None)
    dx, dy, dz = d.unbind(-1)  # (T, HW)
    best = torch.where(dy > 0, (h - o[:, 1:2]) / dy, inf)  # (T, HW) the ground (y down)
    best_id = torch.zeros(best.shape, dtype=torch.int64, device=d.device)  # (T, HW)

    def keep_nearest(s_group: Tensor, ok: Tensor, group_ids: Tensor) -> None:
        """Fold one primitive group's hits ``(T, HW, G)`` into the running nearest hit."""
        s_min, j = s_group.masked_fill_(ok.logical_not_(), inf).min(dim=-1)  # (T, HW)
        closer = s_min < best
        best.copy_(torch.where(closer, s_min, best))
        best_id.copy_(torch.where(closer, group_ids[j], best_id))

    box = torch.arange(M, device=d.device) if keep_box is None else keep_box.nonzero()[:, 0]  # (M',)
    if len(box):
        rel = scene.box_center[box][None] - o[:, None]  # (T, M', 3) centre seen from the camera
        half = scene.box_half[box]  # (M', 3)
        t_near = t_far = None
        for k in range(3):  # slabs, one axis at a time on contiguous (T, HW, M') tensors, few allocations
            inv = 1.0 / d[..., k, None]  # (T, HW, 1)
            near = rel[:, None, :, k] * inv  # (T, HW, M') ray parameter at the slab centre
            span = half[:, k] * inv.abs_()  # (T, HW, M') half the slab's extent along the ray
            far = torch.add(near, span)
            near.sub_(span)
            if t_near is None:
                t_near, t_far = near, far
            else:
                torch.maximum(t_near, near, out=t_near)
                torch.minimum(t_far, far, out=t_far)
        keep_nearest(t_near, (t_far >= t_near) & (t_near > _EPS), 1 + box)

    cyl = torch.arange(C, device=d.device) if keep_cyl is None else keep_cyl.nonzero()[:, 0]  # (C',)
    if len(cyl):
        oc = o[:, None, [0, 2]] - scene.cyl_center[cyl][None, :, [0, 2]]  # (T, C', 2)
        a = (dx * dx + dz * dz)[..., None]  # (T, HW, 1)
        b = d[..., [0, 2]] @ oc.transpose(1, 2)  # (T, HW, C')
        c = (oc * oc).sum(-1)[:, None] - scene.cyl_radius[cyl] ** 2  # (T, 1, C')
        disc = b * b - a * c  # (T, HW, C')
        s = (-b - disc.clamp_min(0).sqrt()) / a  # (T, HW, C')
        y = o[:, None, 1:2] + s * dy[..., None]  # (T, HW, C')
        keep_nearest(s, (disc > 0) & (s > _EPS) & (y >= scene.cyl_top[cyl]) & (y <= h), 1 + M + cyl)

    sph = torch.arange(len(scene.sph_mat), device=d.device) if keep_sph is None else keep_sph.nonzero()[:, 0]
    if len(sph):
        oc = o[:, None] - scene.sph_center[sph][None]  # (T, S', 3)
        a = (d * d).sum(-1, keepdim=True)  # (T, HW, 1)
        b = d @ oc.transpose(1, 2)  # (T, HW, S')
        c = (oc * oc).sum(-1)[:, None] - scene.sph_radius[sph] ** 2  # (T, 1, S')
        disc = b * b - a * c  # (T, HW, S')
        s = (-b - disc.clamp_min(0).sqrt()) / a  # (T, HW, S')
        keep_nearest(s, (disc > 0) & (s > _EPS) & (c > 0), 1 + M + C + sph)

    return best, best_id


def _primitive_table(scene: Scene) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per primitive: kind (P,) (0 ground, 1 box, 2 cylinder, 3 sphere), centre, extent (P, 3), material."""
    dev = scene.box_center.device
    one = torch.ones(1, 3, device=dev)
    cyl_ext = torch.stack([scene.cyl_radius, torch.ones_like(scene.cyl_radius), scene.cyl_radius], -1)
    sph_ext = scene.sph_radius[:, None].expand(-1, 3)
    kind = torch.cat(
        [
            torch.zeros(1, dtype=torch.int64, device=dev),
            torch.full_like(scene.box_mat, 1),
            torch.full_like(scene.cyl_mat, 2),
            torch.full_like(scene.sph_mat, 3),
        ]
    )
    center = torch.cat([torch.zeros(1, 3, device=dev), scene.box_center, scene.cyl_center, scene.sph_center])
    extent = torch.cat([one, scene.box_half, cyl_ext.reshape(-1, 3), sph_ext.reshape(-1, 3)])
    mat = torch.cat(
        [torch.tensor([scene.ground_mat], device=dev), scene.box_mat, scene.cyl_mat, scene.sph_mat]
    )
    return kind, center, extent, mat


def _render(scene: Scene, R: Tensor, t: Tensor, K: Tensor, H: int, W: int) -> tuple[Tensor, Tensor]:
    T = R.shape[0]
    o, d, R_l = _rays(scene, R, t, K, H, W)  # (T, 3), (T, HW, 3), (T, 3, 3)
    s, idx = _trace(scene, o, d, _visible(scene, o, R_l, K, H, W))  # (T, HW)
    s, idx, dirs = s.reshape(-1), idx.reshape(-1), d.reshape(-1, 3)  # (N,), (N,), (N, 3)
    dist = dirs.norm(dim=-1)  # (N,)
    unit = dirs / dist[:, None]  # (N, 3)
    hit = torch.isfinite(s)  # (N,)
    # Shade every ray as if it hit (sky rays at s = 0 on the ground, discarded), then paint the sky
    # on its few rays: cheaper than gathering the hit rays out and scattering them back.
    origin = o[:, None].expand(T, H * W, 3).reshape(-1, 3)  # (N, 3)
    fx = K[..., 0, 0].reshape(-1, 1).expand(T, H * W).reshape(-1)  # (N,)
    rgb = _shade(scene, origin, dirs, unit, dist, torch.where(hit, s, 0.0), idx, fx)  # (N, 3)
    sky = ~hit
    rgb[sky] = _sky(scene, unit[sky])
    rgb = rgb.reshape(T, H, W, 3).permute(0, 3, 1, 2).contiguous()  # (T, 3, H, W)
    return rgb, s.reshape(T, H, W)


def _mirror(scene: Scene, p: Tensor) -> Tensor:
    """Carry layout points or directions ``(..., 3)`` back through the scene's mirror for texture lookups."""
    return p * torch.tensor([scene.mirror, 1.0, 1.0], device=p.device)


def _sky(scene: Scene, unit: Tensor) -> Tensor:
    """Sky colour ``(n, 3)`` of unit directions ``(n, 3)``: gradient, drifting-free clouds, sun glow."""
    elev = (-unit[:, 1]).clamp_min(0.0)  # (n,)
    sky = scene.sky_horizon + (scene.sky_zenith - scene.sky_horizon) * elev[:, None] ** 0.6  # (n, 3)
    m = _mirror(scene, unit)  # (n, 3)
    plane = m[:, [0, 2]] / (elev[:, None] + 0.08)  # (n, 2) a cloud layer above the camera
    n = 0.65 * value_noise(plane * 1.5, scene.seed) + 0.35 * value_noise(plane * 4.0 + 3.0, scene.seed + 1)
    cover = ((n - (1.0 - scene.clouds)) / 0.25 + 0.5).clamp(0.0, 1.0) * (elev * 6.0).clamp(max=1.0)  # (n,)
    sky = sky + (0.93 * (0.75 + 0.25 * scene.sun) - sky) * (0.85 * cover[:, None])
    glow = (unit @ scene.light).clamp_min(0.0) ** 64  # (n,)
    return (sky + 0.6 * glow[:, None] * scene.sun).clamp(0.0, 1.0)


def _box_surface(scene: Scene, q: Tensor, e: Tensor, height: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Normals ``(m, 3)``, surface coordinates ``(m, 2)`` and face index ``(m,)`` of box hits."""
    axis = (q / e).abs().argmax(-1)  # (m,) the slab the point lies on
    normal = F.one_hot(axis, 3).to(q.dtype) * torch.sign(q)  # (m, 3)
    qm = _mirror(scene, q)  # (m, 3)
    uv = torch.where(
        (axis == 0)[:, None],
        torch.stack([qm[:, 2] + e[:, 2], height], -1),
        torch.where(
            (axis == 2)[:, None],
            torch.stack([qm[:, 0] + e[:, 0], height], -1),
            torch.stack([qm[:, 0] + e[:, 0], qm[:, 2] + e[:, 2]], -1),  # the top face
        ),
    )  # (m, 2) walls: along the face and up from the ground
    return normal, uv, axis


def _cylinder_surface(scene: Scene, q: Tensor, e: Tensor, height: Tensor) -> tuple[Tensor, Tensor, None]:
    normal = q * torch.tensor([1.0, 0.0, 1.0], device=q.device) / e[:, :1]  # (m, 3)
    qm = _mirror(scene, q)  # (m, 3)
    return (
        normal,
        torch.stack([e[:, 0] * torch.atan2(qm[:, 2], qm[:, 0]), height], -1),
        None,
    )  # arc length, up


def _sphere_surface(scene: Scene, q: Tensor, e: Tensor, height: Tensor) -> tuple[Tensor, Tensor, None]:
    qm = _mirror(scene, q)  # (m, 3)
    return q / e[:, :1], torch.stack([qm[:, 0] + 0.6 * qm[:, 1], qm[:, 2] - 0.6 * qm[:, 1]], -1), None


_SURFACES = ((1, _box_surface), (2, _cylinder_surface), (3, _sphere_surface))


def _shade(
    scene: Scene, origin: Tensor, dirs: Tensor, unit: Tensor, dist: Tensor, s: Tensor, idx: Tensor, fx: Tensor
) -> Tensor:
    """Colour ``(n, 3)`` of hit rays: procedural albedo, sun + sky light, contact darkening, fog.

    ``dist (n,)``: length of each ray's direction (its unit-z scaling), for the Euclidean fog distance.
    """
    kind_t, center_t, extent_t, mat_t = _primitive_table(scene)
    kind = kind_t[idx]  # (n,)
    p = origin + s[:, None] * dirs  # (n, 3) layout frame
    height = scene.ground_y - p[:, 1]  # (n,) above the ground

    # The ground everywhere first (the commonest surface), then each other kind on its own rays only.
    # Surface coordinates are read at the un-mirrored point, so a reflected scene shows mirrored texels.
    normal = torch.zeros_like(p)  # (n, 3)
    normal[:, 1] = -1.0
    uv = _mirror(scene, p)[:, [0, 2]]  # (n, 2)
    face = torch.zeros_like(idx)  # (n,) faces of a box get their own texture seed
    for k, surface in _SURFACES:
        sel = (kind == k).nonzero()[:, 0]  # (m,)
        if len(sel) == 0:
            continue
        i = idx[sel]  # (m,)
        n_k, uv_k, face_k = surface(scene, p[sel] - center_t[i], extent_t[i], height[sel])
        normal[sel] = n_k
        uv[sel] = uv_k
        if face_k is not None:
            face[sel] = face_k
    face_seed = idx * 3 + face + 7919 * scene.seed  # (n,)

    cos = (normal * unit).sum(-1).abs().clamp_min(0.2)  # (n,) obliquity
    footprint = s / (fx * cos)  # (n,) metres per pixel on the surface
    albedo = shade_albedo(uv, scene.materials.T[:, mat_t[idx]], face_seed, footprint)  # (n, 3)

    ndl = normal @ scene.light  # (n,)
    ndl = torch.where(kind == 3, (ndl + 0.5) / 1.5, ndl).clamp_min(0.0)  # foliage scatters light round
    sky_light = 0.8 + 0.2 * (-normal[:, 1])  # (n,) up-facing surfaces see more sky
    contact = torch.where(kind == 0, 1.0, 1.0 - 0.35 * torch.exp(-height / 0.25))  # (n,)
    light = scene.ambient * sky_light[:, None] + scene.sun * ndl[:, None]  # (n, 3)
    colour = albedo * light * contact[:, None]  # (n, 3)

    fog = torch.exp(-scene.fog_density * s * dist)[:, None]  # (n, 1)
    return (colour * fog + scene.sky_horizon * (1.0 - fog)).clamp_(0.0, 1.0)
