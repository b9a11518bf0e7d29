"""The wall: a footprint polyline (flat panels and tessellated arcs) extruded vertically.

The wall keeps a 2D parametrisation: ``u`` is the arc length along the footprint from its
start (metres), ``v`` the height above the bottom edge (metres). Every texture is a
function of (u, v), and a ray hit on triangle ``k`` maps back to (u, v) exactly because
each footprint segment is one flat quad (two triangles ``2k`` and ``2k + 1``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from posegraph_map.simulator.config import WallConfig


@dataclass
class WallModel:
    poly_xy: np.ndarray  # N x 2 footprint vertices, world frame
    u_vertex_m: np.ndarray  # N, arc length at each vertex
    bottom_z_m: float
    height_m: float
    normals_xy: np.ndarray  # N x 2 smooth (analytic) normals at the vertices, towards the robot
    section_ends_u_m: np.ndarray  # arc length where each section ends (seams between sections)
    rows: int = 1  # the mesh has this many rows of quads up the wall

    # -- derived ----------------------------------------------------------------------
    @property
    def length_m(self) -> float:
        return float(self.u_vertex_m[-1])

    @property
    def area_m2(self) -> float:
        return self.length_m * self.height_m

    @property
    def seg_tangent_xy(self) -> np.ndarray:
        d = np.diff(self.poly_xy, axis=0)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def mesh_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices V x 3, triangles T x 3 int32); triangle normals point towards the robot.

        Footprint segment k, row r is the quad of triangles ``2 (k rows + r)`` and ``+ 1``.
        """
        n, rows = len(self.poly_xy), self.rows
        z = self.bottom_z_m + self.height_m * np.arange(rows + 1) / rows
        verts = np.zeros((n, rows + 1, 3))
        verts[:, :, :2] = self.poly_xy[:, None, :]
        verts[:, :, 2] = z[None, :]
        verts = verts.reshape(-1, 3)
        k, r = np.meshgrid(np.arange(n - 1), np.arange(rows), indexing="ij")
        b0 = (k * (rows + 1) + r).ravel()  # bottom-left of quad (k, r)
        t0, b1, t1 = b0 + 1, b0 + rows + 1, b0 + rows + 2
        tris = np.empty((2 * len(b0), 3), dtype=np.int32)
        tris[0::2] = np.stack([b0, b1, t0], axis=1)
        tris[1::2] = np.stack([b1, t1, t0], axis=1)
        return verts, tris

    def segment_of_u(self, u_m: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(self.u_vertex_m, np.asarray(u_m, float), side="right") - 1
        return np.clip(idx, 0, len(self.poly_xy) - 2)

    def point(self, u_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
        """World points (M x 3) of wall coordinates on the mesh surface."""
        u = np.atleast_1d(np.asarray(u_m, float))
        v = np.broadcast_to(np.asarray(v_m, float), u.shape)
        k = self.segment_of_u(u)
        xy = self.poly_xy[k] + (u - self.u_vertex_m[k])[:, None] * self.seg_tangent_xy[k]
        return np.column_stack([xy, self.bottom_z_m + v])

    def normal(self, u_m: np.ndarray) -> np.ndarray:
        """Smooth unit normals (M x 3) at arc lengths u, pointing away from the wall (towards the robot)."""
        u = np.atleast_1d(np.asarray(u_m, float))
        k = self.segment_of_u(u)
        w = ((u - self.u_vertex_m[k]) / (self.u_vertex_m[k + 1] - self.u_vertex_m[k]))[:, None]
        nxy = (1 - w) * self.normals_xy[k] + w * self.normals_xy[k + 1]
        nxy /= np.linalg.norm(nxy, axis=1, keepdims=True)
        return np.column_stack([nxy, np.zeros(len(u))])

    def tangent(self, u_m: np.ndarray) -> np.ndarray:
        """Unit tangents (M x 3) along increasing u (horizontal)."""
        n = self.normal(u_m)
        return np.column_stack([-n[:, 1], n[:, 0], np.zeros(len(n))])

    def uv_of_hits(self, points_world: np.ndarray, triangle_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) of ray hits given their world points and the mesh triangle they hit."""
        k = np.asarray(triangle_ids, np.int64) // (2 * self.rows)
        rel = points_world[:, :2] - self.poly_xy[k]
        u = self.u_vertex_m[k] + np.einsum("ij,ij->i", rel, self.seg_tangent_xy[k])
        v = points_world[:, 2] - self.bottom_z_m
        return u, v

    def signed_distance_xy(self, points: np.ndarray) -> np.ndarray:
        """Horizontal signed distance of points to the wall footprint (positive on the robot's side)."""
        p = np.atleast_2d(points)[:, :2]
        a = self.poly_xy[:-1]
        d = np.diff(self.poly_xy, axis=0)
        L2 = np.einsum("ij,ij->i", d, d)
        t = np.clip(((p[:, None, :] - a[None]) * d[None]).sum(-1) / L2[None], 0, 1)
        closest = a[None] + t[..., None] * d[None]
        dist = np.linalg.norm(p[:, None, :] - closest, axis=2)
        k = np.argmin(dist, axis=1)
        tang = d[k] / np.sqrt(L2[k])[:, None]
        nrm = np.column_stack([tang[:, 1], -tang[:, 0]])
        side = np.sign(np.einsum("ij,ij->i", p - closest[np.arange(len(p)), k], nrm))
        side[side == 0] = 1
        return dist[np.arange(len(p)), k] * side


def build_wall(config: WallConfig, station0_u_m: float, wall_distance_m: float) -> WallModel:
    """Tessellate the footprint and place it so station 0's base is the world origin.

    At ``u = station0_u_m`` the wall runs along +x at y = ``wall_distance_m``, its normal -y.
    """
    pts = [np.zeros(2)]
    normals = []
    heading = 0.0  # radians, direction of increasing u
    ends = []

    def left_normal(h: float) -> np.ndarray:  # the robot is on the right of the walking direction
        return np.array([math.sin(h), -math.cos(h)])

    normals.append(left_normal(heading))
    for section in config.sections:
        if section.kind == "flat":
            n_steps = max(1, int(math.ceil(section.length_m / config.mesh_cell_m)))
            for s in range(1, n_steps + 1):
                pts.append(pts[-1] + section.length_m / n_steps * np.array([math.cos(heading), math.sin(heading)]))
                normals.append(left_normal(heading))
        else:
            turn = math.radians(section.angle_deg) * (-1.0 if section.bend == "concave" else 1.0)
            arc_len = section.radius_m * abs(turn)
            n_steps = max(2, int(math.ceil(arc_len / config.chord_m)))
            # Vertices on the arc; chords between them. Arc centre is on the turning side.
            side = 1.0 if turn > 0 else -1.0
            centre = pts[-1] + section.radius_m * np.array([-math.sin(heading), math.cos(heading)]) * side
            start_angle = heading - side * math.pi / 2
            for s in range(1, n_steps + 1):
                a = start_angle + turn * s / n_steps
                p = centre + section.radius_m * np.array([math.cos(a), math.sin(a)])
                pts.append(p)
                normals.append(left_normal(heading + turn * s / n_steps))
            heading += turn
        ends.append(len(pts) - 1)
    poly = np.array(pts)
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    u_vertex = np.concatenate([[0.0], np.cumsum(seg)])
    rows = max(1, int(math.ceil(config.height_m / config.mesh_cell_m)))
    wall = WallModel(poly, u_vertex, 0.0, config.height_m, np.array(normals), u_vertex[ends], rows)
    # Place: the point at station0_u_m goes to (0, wall_distance_m) with the wall along +x there.
    p0 = wall.point([station0_u_m], [0.0])[0, :2]
    t0 = wall.tangent([station0_u_m])[0, :2]
    ang = -math.atan2(t0[1], t0[0])
    R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    poly_w = (poly - p0) @ R.T + np.array([0.0, wall_distance_m])
    normals_w = np.array(normals) @ R.T
    return WallModel(poly_w, u_vertex, config.bottom_z_m, config.height_m, normals_w, u_vertex[ends], rows)


def make_open3d_mesh(wall: WallModel):
    import open3d as o3d

    verts, tris = wall.mesh_arrays()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(tris))
    mesh.compute_triangle_normals()
    mesh.compute_vertex_normals()
    return mesh


def write_wall_ply(wall: WallModel, path) -> None:
    import open3d as o3d

    mesh = make_open3d_mesh(wall)
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False):
        raise OSError(f"open3d could not write {path}")
