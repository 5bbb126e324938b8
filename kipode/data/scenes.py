"""Table-top scenes: objects standing on a support plane, seen by a camera of a hand-held capture.

The scheme (what :func:`kipode.data.synthetic.write_dataset` draws with ``layout="table"``):

* The world frame has the table as its plane ``z = 0``, ``z`` up. Each annotated object stands
  upright (its model ``z`` axis up, as LM-O's and YCB-V's models are modelled), tilted by a few
  degrees at most, turned by any yaw about ``z``, its lowest point on the table. The objects form
  a cluster of about ``cluster_radius`` metres, their footprints kept apart.
* Some of the annotated objects are moved in front of another one, between it and the camera: the
  dataset's own objects are the occluders, partly hiding the target as they do on a real table.
* The camera looks at a random point of the cluster from any azimuth, an elevation above the table
  and a distance drawn from ranges (LM-O's ``dataset_info.md`` documents its test poses as 346 to
  1500 mm away, azimuth 0 to 360 degrees, elevation -14 to 89 degrees, few below 0), with a small
  roll about its optical axis, as a hand-held camera has.
* Distractors (meshes that are not annotated) stand around the cluster on the same table.

Frames follow STYLE rule 2: ``world_R_obj``, ``cam_R_world``, and the annotated pose
``cam_R_obj = cam_R_world @ world_R_obj`` (BOP's ``cam_R_m2c``). Units: metres and radians.
Every draw comes from the ``numpy.random.Generator`` passed in, so a scene is reproducible.

Example:
    >>> import numpy as np
    >>> cam_R_world, cam_t_world = look_at(np.array([1.0, 0, 0.5]), np.zeros(3))
    >>> bool(np.allclose(cam_R_world @ cam_R_world.T, np.eye(3)))
    True
    >>> [round(float(x), 6) for x in cam_R_world @ np.zeros(3) + cam_t_world]  # the target ...
    [0.0, 0.0, 1.118034]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TableCapture", "look_at", "upright_rotation", "sample_table_scene", "sample_table_world",
           "table_cameras"]


@dataclass(frozen=True)
class TableCapture:
    """The ranges a table-top scene is drawn from.

    Attributes:
        distance: camera distance to the point it looks at, metres ``(near, far)``.
        elevation_deg: camera elevation above the table plane, degrees ``(low, high)``.
        roll_deg: standard deviation of the camera's roll about its optical axis, degrees.
        tilt_deg: standard deviation of an object's tilt away from upright, degrees.
        cluster_radius: radius of the disc the objects stand in, metres.
        in_front: inclusive range of annotated objects moved in front of another one.
    """

    distance: tuple[float, float] = (0.4, 1.5)
    elevation_deg: tuple[float, float] = (0.0, 89.0)
    roll_deg: float = 8.0
    tilt_deg: float = 3.0
    cluster_radius: float = 0.25
    in_front: tuple[int, int] = (0, 2)

    def __post_init__(self):
        if not 0 < self.distance[0] <= self.distance[1]:
            raise ValueError(f"distance: need 0 < near <= far (metres), got {self.distance!r}")
        if not -90 <= self.elevation_deg[0] <= self.elevation_deg[1] <= 90:
            raise ValueError(f"elevation_deg: need -90 <= low <= high <= 90, got {self.elevation_deg!r}")
        if self.roll_deg < 0 or self.tilt_deg < 0 or self.cluster_radius <= 0:
            raise ValueError("roll_deg and tilt_deg must be >= 0 and cluster_radius > 0")
        if not 0 <= self.in_front[0] <= self.in_front[1]:
            raise ValueError(f"in_front: need 0 <= low <= high, got {self.in_front!r}")


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation ``(3, 3)`` by ``angle`` radians about the unit ``axis``."""
    x, y, z = axis
    Kx = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The OpenCV camera at ``eye`` looking at ``target`` with the world's ``z`` up in the image.

    Args:
        eye: camera centre in the world, ``(3,)`` metres.
        target: the point on the optical axis, ``(3,)`` metres (not straight above or below ``eye``).
        roll: rotation of the image about the optical axis, radians.

    Returns:
        ``(cam_R_world (3, 3), cam_t_world (3,))``: x right, y down, z forward.
    """
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    n = np.linalg.norm(right)
    if n < 1e-9:
        raise ValueError("look_at: the camera looks straight up or down; the image's up is undefined")
    right /= n
    down = np.cross(forward, right)
    cam_R_world = np.stack([right, down, forward])  # rows: the camera's axes in the world
    c, s = np.cos(roll), np.sin(roll)
    cam_R_world = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ cam_R_world
    return cam_R_world, -cam_R_world @ eye


def upright_rotation(rng: np.random.Generator, tilt_deg: float = 3.0) -> np.ndarray:
    """``world_R_obj`` ``(3, 3)`` of an object standing upright: any yaw about ``z``, then a tilt of
    ``N(0, tilt_deg)`` degrees about a random horizontal axis."""
    yaw = rng.uniform(0, 2 * np.pi)
    Rz = _rotation_about(np.array([0.0, 0.0, 1.0]), yaw)
    phi = rng.uniform(0, 2 * np.pi)
    tilt = np.deg2rad(rng.normal(0.0, tilt_deg))
    return _rotation_about(np.array([np.cos(phi), np.sin(phi), 0.0]), tilt) @ Rz


def _stand(vertices: np.ndarray, world_R_obj: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``world_t_obj`` ``(3,)`` that puts the object's lowest vertex on the table at ``xy``."""
    z_low = float((vertices @ world_R_obj.T)[:, 2].min())
    return np.array([xy[0], xy[1], -z_low])


def _footprint(vertices: np.ndarray) -> float:
    """Radius of the object's footprint on the table: its largest distance from ``z``, metres."""
    return float(np.linalg.norm(vertices[:, :2], axis=1).max())


def _place(rng, radius: float, placed: list, centre: np.ndarray, spread: float,
           tries: int = 30) -> np.ndarray:
    """A point ``(2,)`` near ``centre`` (within ``spread``) whose footprint keeps clear of ``placed``."""
    xy = centre
    for _ in range(tries):
        r, a = spread * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        xy = centre + r * np.array([np.cos(a), np.sin(a)])
        if all(np.linalg.norm(xy - p) > 0.9 * (radius + q) for p, q in placed):
            break
    return xy


def sample_table_scene(rng: np.random.Generator, meshes: list, distractors: list, capture: TableCapture):
    """Poses of a table-top scene in the camera frame.

    Args:
        rng: the generator every draw comes from.
        meshes: the annotated objects' meshes (``trimesh.Trimesh``, metres, model ``z`` up).
        distractors: meshes to stand around the cluster, not annotated.
        capture: the ranges of the scene and the camera.

    Returns:
        ``(objects, others)``: ``objects`` a list of ``(cam_R_obj (3, 3), cam_t_obj (3,))``, one per
        annotated mesh in order; ``others`` the same for ``distractors``.
    """
    verts = [np.asarray(m.vertices) for m in meshes]
    radii = [_footprint(v) for v in verts]
    world, placed = [], []
    for rad in radii:
        R = upright_rotation(rng, capture.tilt_deg)
        xy = _place(rng, rad, placed, np.zeros(2), capture.cluster_radius)
        placed.append((xy, rad))
        world.append([R, xy])
    # The camera: any azimuth, an elevation above the table, looking at a point of the cluster.
    aim = _place(rng, 0.0, [], np.zeros(2), 0.5 * capture.cluster_radius)
    target = np.array([aim[0], aim[1], 0.05])
    dist = rng.uniform(*capture.distance)
    elev = np.deg2rad(rng.uniform(*capture.elevation_deg))
    azim = rng.uniform(0, 2 * np.pi)
    eye = target + dist * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    # Occluders of the dataset's own: move some objects between another one and the camera.
    n_front = min(int(rng.integers(capture.in_front[0], capture.in_front[1] + 1)), len(meshes) - 1)
    if n_front > 0:
        movers = rng.choice(len(meshes), size=n_front, replace=False)
        for j in movers:
            others = [i for i in range(len(meshes)) if i != j]
            i = others[int(rng.integers(len(others)))]
            towards = eye[:2] - world[i][1]
            towards /= max(np.linalg.norm(towards), 1e-9)
            side = np.array([-towards[1], towards[0]])
            gap = radii[i] + radii[j] + rng.uniform(0.0, 0.05)
            world[j][1] = world[i][1] + gap * towards + rng.uniform(-1.0, 1.0) * radii[i] * side
    roll = np.deg2rad(rng.normal(0.0, capture.roll_deg))
    cam_R_world, cam_t_world = look_at(eye, target, roll)

    def to_camera(R, xy, v):
        t = _stand(v, R, xy)
        return cam_R_world @ R, cam_R_world @ t + cam_t_world

    objects = [to_camera(R, xy, v) for (R, xy), v in zip(world, verts)]
    others = []
    all_placed = [(xy, r) for (_, xy), r in zip(world, radii)]
    for m in distractors:
        v = np.asarray(m.vertices)
        rad = _footprint(v)
        xy = _place(rng, rad, all_placed, np.zeros(2), 2.5 * capture.cluster_radius)
        all_placed.append((xy, rad))
        others.append(to_camera(upright_rotation(rng, 90.0 * rng.random()), xy, v))
    return objects, others


def sample_table_world(rng: np.random.Generator, meshes: list, distractors: list, capture: TableCapture):
    """Poses of a static table-top scene in the *world* frame (the table is ``z = 0``), for many cameras.

    The objects stand upright in a cluster of ``capture.cluster_radius`` and the distractors around
    it, as in :func:`sample_table_scene`; no object is moved in front of another, since "in front"
    depends on a camera (several cameras see the objects occlude each other from their own sides).
    Cameras come from :func:`table_cameras`.

    Args:
        rng: the generator every draw comes from.
        meshes: the annotated objects' meshes (``trimesh.Trimesh``, metres, model ``z`` up).
        distractors: meshes to stand around the cluster, not annotated.
        capture: the ranges of the scene (``tilt_deg``, ``cluster_radius``).

    Returns:
        ``(objects, others)``: lists of ``(world_R_obj (3, 3), world_t_obj (3,) metres)``, one per
        mesh of ``meshes`` and of ``distractors``, in order.
    """
    verts = [np.asarray(m.vertices) for m in meshes]
    objects, placed = [], []
    for v in verts:
        rad = _footprint(v)
        R = upright_rotation(rng, capture.tilt_deg)
        xy = _place(rng, rad, placed, np.zeros(2), capture.cluster_radius)
        placed.append((xy, rad))
        objects.append((R, _stand(v, R, xy)))
    others = []
    for m in distractors:
        v = np.asarray(m.vertices)
        rad = _footprint(v)
        xy = _place(rng, rad, placed, np.zeros(2), 2.5 * capture.cluster_radius)
        placed.append((xy, rad))
        R = upright_rotation(rng, 90.0 * rng.random())
        others.append((R, _stand(v, R, xy)))
    return objects, others


def table_cameras(rng: np.random.Generator, views: int, capture: TableCapture, *,
                  azimuth_jitter: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """``views`` cameras around one table-top scene, all looking at one point of its cluster.

    The point is drawn within half the cluster radius, 5 cm above the table. Camera ``k`` sits at the
    azimuth ``a_0 + 2 pi k / views`` (``a_0`` uniform) plus a uniform jitter of ``+- azimuth_jitter``
    of the spacing, an elevation and a distance drawn from ``capture``'s ranges and a roll of
    ``N(0, capture.roll_deg)`` degrees (:func:`look_at`), so consecutive cameras see the scene from
    sides about ``360 / views`` degrees apart.

    Args:
        rng: the generator every draw comes from.
        views: the number of cameras, ``>= 1``.
        capture: the ranges of the cameras (``distance``, ``elevation_deg``, ``roll_deg``,
            ``cluster_radius``).
        azimuth_jitter: the azimuth's jitter, a fraction of ``2 pi / views`` in ``[0, 0.5]``.

    Returns:
        ``(cam_R_world (views, 3, 3), cam_t_world (views, 3))``: ``x_cam = cam_R_world @ x_world +
        cam_t_world``, metres.
    """
    if isinstance(views, bool) or not isinstance(views, int | np.integer) or views < 1:
        raise ValueError(f"views: must be a positive int, got {views!r}")
    if not 0.0 <= azimuth_jitter <= 0.5:
        raise ValueError(f"azimuth_jitter: must lie in [0, 0.5] (a fraction of the spacing), "
                         f"got {azimuth_jitter!r}")
    aim = _place(rng, 0.0, [], np.zeros(2), 0.5 * capture.cluster_radius)
    target = np.array([aim[0], aim[1], 0.05])
    a0 = rng.uniform(0, 2 * np.pi)
    step = 2 * np.pi / views
    Rs, ts = [], []
    for k in range(int(views)):
        azim = a0 + k * step + rng.uniform(-azimuth_jitter, azimuth_jitter) * step
        elev = np.deg2rad(rng.uniform(*capture.elevation_deg))
        dist = rng.uniform(*capture.distance)
        eye = target + dist * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim),
                                        np.sin(elev)])
        R, t = look_at(eye, target, np.deg2rad(rng.normal(0.0, capture.roll_deg)))
        Rs.append(R)
        ts.append(t)
    return np.stack(Rs), np.stack(ts)
