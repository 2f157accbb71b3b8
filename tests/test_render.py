"""Tests of pipeline/render.py (depth rendering) with pipeline/views.py cameras:
known boxes at known distances, back-projection round trips, scaled cameras, the OpenGL
convention, and generated views of a synthetic room and of an object-sized scan."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from pipeline.config import InputConfig, ViewsConfig
from pipeline.detection import seen_mask
from pipeline.io import scan_from_arrays
from pipeline.render import DepthRenderer, pixel_rays, splat_depth, splat_depth_index
from pipeline.evaluation.synth import SynthConfig, make_pair
from pipeline.views import Camera, backproject, generate_views, look_at, parse_poses, project

W, H, F = 65, 49, 40.0   # odd size: the centre pixel (32, 24) lies on the optical axis


def _cam(c2w=None, **kw) -> Camera:
    args = dict(width=W, height=H, fx=F, fy=F, cx=(W - 1) / 2, cy=(H - 1) / 2,
                camera_to_world=np.eye(4) if c2w is None else c2w)
    args.update(kw)
    return Camera(**args)


def _box_arrays(size=(1.0, 1.0, 1.0), centre=(0.0, 0.0, 2.5)):
    box = o3d.geometry.TriangleMesh.create_box(*size)
    v = np.asarray(box.vertices) - np.asarray(size) / 2 + np.asarray(centre)
    return v, np.asarray(box.triangles)


def _box_surface_points(size, centre, step=0.01):
    """Regular grid points on the six faces of an axis-aligned box."""
    half = np.asarray(size) / 2
    pts = []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        ga = np.arange(-half[a], half[a] + 1e-9, step)
        gb = np.arange(-half[b], half[b] + 1e-9, step)
        A, B = np.meshgrid(ga, gb, indexing="ij")
        for sign in (-1, 1):
            p = np.zeros((A.size, 3))
            p[:, a], p[:, b], p[:, axis] = A.ravel(), B.ravel(), sign * half[axis]
            pts.append(p)
    return np.concatenate(pts) + np.asarray(centre)


@pytest.fixture(scope="module")
def box_mesh_scan():
    v, t = _box_arrays()
    return scan_from_arrays(v, None, t, InputConfig(sample_spacing=0.02))


def test_raycast_depth_of_a_box_face_at_known_distance(box_mesh_scan):
    # camera at the origin looking along +z; the box's near face is the plane z = 2
    depth = DepthRenderer(box_mesh_scan, 0.01).render(_cam())
    assert depth.shape == (H, W) and depth.dtype == np.float32
    assert abs(depth[24, 32] - 2.0) < 1e-3
    # the face spans |x|, |y| <= 0.5 at z = 2: +-10 px about the centre; all of it is at depth 2
    assert np.allclose(depth[24 - 9:24 + 10, 32 - 9:32 + 10], 2.0, atol=1e-3)
    # outside the box: no surface
    assert np.isinf(depth[0, 0]) and np.isinf(depth[24, 0]) and np.isinf(depth[24, W - 1])
    assert np.isinf(depth[24, 32 + 12]) and np.isinf(depth[24 - 12, 32])
    assert np.isfinite(depth).sum() == pytest.approx(21 * 21, abs=2 * 21 + 4)


def test_raycast_depth_is_along_the_optical_axis_not_the_ray(box_mesh_scan):
    depth = DepthRenderer(box_mesh_scan, 0.01).render(_cam())
    # an off-centre pixel on the face: ray length is longer than 2, depth is still 2
    assert abs(depth[24 + 8, 32 + 8] - 2.0) < 1e-3
    rays = pixel_rays(_cam())
    assert rays.shape == (W * H, 6)
    assert np.allclose(rays[:, 5], 1.0)            # direction's z component is 1 (identity pose)


def test_raycast_from_a_moved_camera(box_mesh_scan):
    # camera 3 m in front of the face x = +0.5 of the box (centre (0, 0, 2.5)), looking along -x
    eye = np.array([3.5, 0.0, 2.5])
    cam = _cam(look_at(eye, np.array([0.0, 0.0, 2.5])))
    depth = DepthRenderer(box_mesh_scan, 0.01).render(cam)
    assert abs(depth[24, 32] - 3.0) < 1e-3
    assert np.isinf(depth[0, 0])


def test_point_splat_depth_of_a_box_face():
    pts = _box_surface_points((1.0, 1.0, 1.0), (0.0, 0.0, 2.5), step=0.01)
    scan = scan_from_arrays(pts, None, None, InputConfig(sample_spacing=0.01))
    assert scan.kind == "points"
    depth = DepthRenderer(scan, 0.75 * scan.spacing).render(_cam())
    assert abs(depth[24, 32] - 2.0) < 0.01
    assert np.all(np.abs(depth[24 - 8:24 + 9, 32 - 8:32 + 9] - 2.0) < 0.01)   # no holes in the face
    assert np.isinf(depth[0, 0]) and np.isinf(depth[24, 0]) and np.isinf(depth[H - 1, W - 1])


def test_splat_keeps_the_nearest_point_and_ignores_points_behind_the_camera():
    cam = _cam()
    pts = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 2.0], [0.0, 0.0, 4.0], [0.0, 0.0, -2.0]])
    depth = splat_depth(pts, cam, radius=0.01)
    assert depth[24, 32] == pytest.approx(2.0)
    assert np.isfinite(depth).sum() == 1
    behind = splat_depth(np.array([[0.0, 0.0, -2.0]]), cam, 0.01)
    assert np.isinf(behind).all()


def test_indexed_splat_says_which_point_each_pixel_shows():
    cam = _cam()
    pts = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 2.0], [0.0, 0.0, 4.0], [0.0, 0.0, -2.0], [0.5, 0.0, 2.5]])
    depth, index = splat_depth_index(pts, cam, radius=0.01)
    np.testing.assert_array_equal(depth, splat_depth(pts, cam, radius=0.01))   # the very same depths
    assert index[24, 32] == 1 and index.dtype == np.int32                   # the nearest of the three
    assert index[24, 32 + 8] == 4                                            # 0.5 m right at 2.5 m: 8 px
    assert ((index >= 0) == np.isfinite(depth)).all() and (index[np.isinf(depth)] == -1).all()
    # a face of a box seen from an angle: every drawn pixel shows a point at exactly its depth
    box = _box_surface_points((1.0, 1.0, 1.0), (0.2, -0.1, 2.5), step=0.01)
    cam2 = _cam(look_at(np.array([1.2, -1.5, 0.4]), np.array([0.2, -0.1, 2.5])))
    depth, index = splat_depth_index(box, cam2, radius=0.0075)
    drawn = index >= 0
    assert drawn.sum() > 300
    _, _, z = project(box[index[drawn]], cam2)
    np.testing.assert_array_equal(z.astype(np.float32), depth[drawn])


def test_backproject_then_project_round_trip(box_mesh_scan):
    eye = np.array([1.7, -2.2, 1.1])
    cam = _cam(look_at(eye, np.array([0.1, 0.2, 2.4])), fx=45.0, fy=38.0, cx=30.2, cy=25.7)
    depth = DepthRenderer(box_mesh_scan, 0.01).render(cam)
    mask = np.isfinite(depth)
    assert mask.sum() > 200
    pts = backproject(depth, cam, mask)
    v, u = np.nonzero(mask)
    pu, pv, pz = project(pts, cam)
    assert np.allclose(pu, u, atol=1e-6) and np.allclose(pv, v, atol=1e-6)
    assert np.allclose(pz, depth[mask], atol=1e-6)
    # the back-projected points lie on the box's surface (|x|, |y| <= .5, 2 <= z <= 3, one face)
    c = pts - np.array([0.0, 0.0, 2.5])
    assert np.all(np.abs(c) <= 0.5 + 1e-3)
    assert np.allclose(np.abs(c).max(axis=1), 0.5, atol=1e-3)


def test_a_known_pixel_maps_to_a_known_point():
    cam = _cam()
    depth = np.full((H, W), np.inf)
    depth[24, 42] = 2.0                      # u - cx = 10 px = 0.25 * f -> x = 0.25 * 2
    depth[14, 32] = 4.0                      # v - cy = -10 px -> y = -0.25 * 4
    pts = backproject(depth, cam)
    assert pts[np.argsort(pts[:, 2])] == pytest.approx(np.array([[0.5, 0.0, 2.0], [0.0, -1.0, 4.0]]))
    # the same pixel in a moved and turned camera: X = R (K^-1 [u v 1] d) + t
    r = o3d.geometry.get_rotation_matrix_from_xyz([0.3, -0.5, 1.1])
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = r, [1.0, 2.0, 3.0]
    only = np.zeros((H, W), dtype=bool)
    only[24, 42] = True
    p = backproject(depth, _cam(c2w), only)
    assert p[0] == pytest.approx(r @ [0.5, 0.0, 2.0] + [1.0, 2.0, 3.0])


@pytest.mark.parametrize("s", [0.5, 0.25, 2.0])
def test_scaled_camera_keeps_the_principal_ray_and_the_image_frame(s):
    c2w = look_at(np.array([0.3, -1.0, 1.2]), np.array([2.0, 1.0, 0.5]))
    cam = Camera(640, 480, 525.0, 520.0, 319.5, 239.5, c2w)
    sc = cam.scaled(s)
    assert (sc.width, sc.height) == (round(640 * s), round(480 * s))
    # the principal point is still the optical axis; pixel-centre convention kept:
    # a world point at pixel (u, v) lands at ((u + .5) s - .5, (v + .5) s - .5)
    pts = np.array([[2.0, 1.0, 0.5], [2.5, 0.3, 1.0], [1.0, 1.5, 0.0]])
    u, v, z = project(pts, cam)
    us, vs, zs = project(pts, sc)
    assert np.allclose(us, (u + 0.5) * s - 0.5) and np.allclose(vs, (v + 0.5) * s - 0.5)
    assert np.allclose(zs, z)
    axis = c2w[:3, 3] + 2.0 * c2w[:3, 2]                 # a point on the optical axis
    ua, va, _ = project(axis[None], sc)
    assert (ua[0], va[0]) == pytest.approx((sc.cx, sc.cy))
    # the image corners (outer pixel edges) see the same rays
    edge = np.array([[-0.5, -0.5], [639.5, 479.5]])
    for (eu, ev) in edge:
        d = np.array([(eu - cam.cx) / cam.fx, (ev - cam.cy) / cam.fy, 1.0])
        ds = np.array([((eu + 0.5) * s - 0.5 - sc.cx) / sc.fx, ((ev + 0.5) * s - 0.5 - sc.cy) / sc.fy, 1.0])
        assert np.allclose(d, ds)
    assert cam.scaled(1.0) is cam


def test_scaled_camera_renders_the_same_depth(box_mesh_scan):
    cam = _cam(width=129, height=97, fx=80.0, fy=80.0, cx=64.0, cy=48.0)
    r = DepthRenderer(box_mesh_scan, 0.01)
    d1 = r.render(cam)
    d2 = r.render(cam.scaled(0.5))
    assert d2.shape == (48, 64) or d2.shape == (49, 65)
    assert abs(d1[48, 64] - 2.0) < 1e-3
    assert abs(d2[d2.shape[0] // 2, d2.shape[1] // 2] - 2.0) < 1e-3
    # same share of the image covered by the box
    assert np.isfinite(d1).mean() == pytest.approx(np.isfinite(d2).mean(), abs=0.03)


def test_opengl_pose_sees_a_box_along_minus_z():
    v, t = _box_arrays(centre=(0.0, 0.0, -2.5))        # near face at z = -2
    scan = scan_from_arrays(v, None, t, InputConfig(sample_spacing=0.02))
    intr = dict(width=W, height=H, fx=F, fy=F, cx=(W - 1) / 2, cy=(H - 1) / 2)
    gl = parse_poses({"intrinsics": intr, "convention": "opengl", "frames": [{"camera_to_world": np.eye(4).tolist()}]})[0]
    cv = parse_poses({"intrinsics": intr, "convention": "opencv", "frames": [{"camera_to_world": np.eye(4).tolist()}]})[0]
    r = DepthRenderer(scan, 0.01)
    d = r.render(gl)
    assert abs(d[24, 32] - 2.0) < 1e-3
    assert np.isinf(r.render(cv)).all()                # the OpenCV reading looks away from it
    # OpenGL y is up and x right: world +y is above the image centre, +x right of it
    u, v_, z = project(np.array([[0.0, 0.5, -2.0], [0.5, 0.0, -2.0]]), gl)
    assert v_[0] < gl.cy and u[0] == pytest.approx(gl.cx)
    assert u[1] > gl.cx and v_[1] == pytest.approx(gl.cy)
    assert z == pytest.approx([2.0, 2.0])


def test_generated_views_cover_a_synthetic_room():
    pair = make_pair(0, SynthConfig(num_views=1))
    ref = pair.reference
    cams = generate_views(ref.points, ViewsConfig(width=160, height=120))
    assert 1 <= len(cams) <= ViewsConfig().max_views
    lo, hi = ref.points.min(axis=0), ref.points.max(axis=0)
    centres = np.array([c.center for c in cams])
    assert np.all((centres >= lo) & (centres <= hi))     # room views stand inside the room
    scan = scan_from_arrays(ref.points, ref.colors, ref.triangles, InputConfig(sample_spacing=0.05))
    r = DepthRenderer(scan, 0.015)
    depths = [r.render(c) for c in cams]
    tol = 0.02 * 3 + 0.01          # as the pipeline: 3 x its 2 cm sample spacing + 1 cm
    cov = seen_mask(scan.points, depths, cams, tol).mean()
    assert cov > 0.6
    # a single view sees only a part: the coverage measure is not trivially 1
    one = seen_mask(scan.points, depths[:1], cams[:1], tol).mean()
    assert one < 0.5


def test_object_sized_scan_gets_ring_views_that_see_it():
    v, t = _box_arrays(size=(0.5, 0.4, 0.3), centre=(1.0, 2.0, 0.15))
    scan = scan_from_arrays(v, None, t, InputConfig(sample_spacing=0.01))
    cams = generate_views(scan.points, ViewsConfig(width=96, height=72))
    assert len(cams) >= 16
    centre = np.array([1.0, 2.0, 0.15])
    dist = np.array([np.linalg.norm(c.center - centre) for c in cams])
    assert np.all(dist > 0.5)                           # outside the object, around it
    r = DepthRenderer(scan, 0.01)
    depths = [r.render(c) for c in cams]
    for c, d in zip(cams, depths):
        u, v_, z = project(centre[None], c)
        assert (u[0], v_[0]) == pytest.approx((c.cx, c.cy), abs=1.0)   # looks at its centre
        assert np.isfinite(d[c.height // 2, c.width // 2])            # and sees it there
    assert seen_mask(scan.points, depths, cams, 3 * scan.spacing + 0.01).mean() > 0.8
