//! Low-poly unit meshes (cube, cylinder, sphere) that the renderer scales and places.
//!
//! Every mesh is convex and centred on its origin, and every triangle is wound
//! counter-clockwise seen from outside, so (v1 - v0) × (v2 - v0) is the outward normal; the
//! renderer relies on that for back-face culling and lighting.

use nalgebra::Vector3;
use std::f32::consts::{PI, TAU};

/// One triangle's vertices in the mesh frame.
pub type Triangle = [Vector3<f32>; 3];

/// Which unit mesh a body uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshKind {
    /// The cube [-1, 1]³; scale by half extents.
    Cube,
    /// A prism approximating the cylinder of radius 1 about z, z in [-1, 1].
    Cylinder,
    /// A polyhedron approximating the unit sphere.
    Sphere,
}

/// The unit meshes, built once.
#[derive(Debug, Clone)]
pub struct Meshes {
    cube: Vec<Triangle>,
    cylinder: Vec<Triangle>,
    sphere: Vec<Triangle>,
}

/// Sides of the cylinder prism.
const CYLINDER_SIDES: usize = 12;
/// Latitude bands and longitude segments of the sphere.
const SPHERE_BANDS: usize = 6;
const SPHERE_SEGMENTS: usize = 10;

impl Default for Meshes {
    fn default() -> Self {
        Self::new()
    }
}

impl Meshes {
    /// Builds the three unit meshes.
    pub fn new() -> Self {
        Self {
            cube: cube(),
            cylinder: cylinder(CYLINDER_SIDES),
            sphere: sphere(SPHERE_BANDS, SPHERE_SEGMENTS),
        }
    }

    /// The triangles of one mesh.
    pub fn triangles(&self, kind: MeshKind) -> &[Triangle] {
        match kind {
            MeshKind::Cube => &self.cube,
            MeshKind::Cylinder => &self.cylinder,
            MeshKind::Sphere => &self.sphere,
        }
    }
}

/// Adds a triangle, flipping it if needed so its normal points away from the origin
/// (valid because every mesh here is convex around the origin).
fn push_outward(tris: &mut Vec<Triangle>, a: Vector3<f32>, b: Vector3<f32>, c: Vector3<f32>) {
    let normal = (b - a).cross(&(c - a));
    if normal.norm_squared() < 1e-12 {
        return;
    }
    let centroid = (a + b + c) / 3.0;
    if normal.dot(&centroid) >= 0.0 {
        tris.push([a, b, c]);
    } else {
        tris.push([a, c, b]);
    }
}

fn quad(
    tris: &mut Vec<Triangle>,
    a: Vector3<f32>,
    b: Vector3<f32>,
    c: Vector3<f32>,
    d: Vector3<f32>,
) {
    push_outward(tris, a, b, c);
    push_outward(tris, a, c, d);
}

fn cube() -> Vec<Triangle> {
    let mut tris = Vec::with_capacity(12);
    for axis in 0..3 {
        for sign in [-1.0f32, 1.0] {
            // The face perpendicular to `axis`; u and v walk its corners in a loop.
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let corner = |su: f32, sv: f32| {
                let mut p = Vector3::zeros();
                p[axis] = sign;
                p[u] = su;
                p[v] = sv;
                p
            };
            quad(
                &mut tris,
                corner(-1.0, -1.0),
                corner(1.0, -1.0),
                corner(1.0, 1.0),
                corner(-1.0, 1.0),
            );
        }
    }
    tris
}

fn cylinder(sides: usize) -> Vec<Triangle> {
    let mut tris = Vec::with_capacity(4 * sides);
    let ring = |i: usize, z: f32| {
        let a = TAU * i as f32 / sides as f32;
        Vector3::new(a.cos(), a.sin(), z)
    };
    let (top, bottom) = (Vector3::new(0.0, 0.0, 1.0), Vector3::new(0.0, 0.0, -1.0));
    for i in 0..sides {
        let j = (i + 1) % sides;
        quad(
            &mut tris,
            ring(i, -1.0),
            ring(j, -1.0),
            ring(j, 1.0),
            ring(i, 1.0),
        );
        push_outward(&mut tris, top, ring(i, 1.0), ring(j, 1.0));
        push_outward(&mut tris, bottom, ring(i, -1.0), ring(j, -1.0));
    }
    tris
}

fn sphere(bands: usize, segments: usize) -> Vec<Triangle> {
    let mut tris = Vec::with_capacity(2 * bands * segments);
    let point = |band: usize, seg: usize| {
        let polar = PI * band as f32 / bands as f32;
        let azimuth = TAU * seg as f32 / segments as f32;
        Vector3::new(
            polar.sin() * azimuth.cos(),
            polar.sin() * azimuth.sin(),
            polar.cos(),
        )
    };
    for band in 0..bands {
        for seg in 0..segments {
            let next = (seg + 1) % segments;
            // At the poles two corners coincide and push_outward drops the sliver.
            quad(
                &mut tris,
                point(band, seg),
                point(band + 1, seg),
                point(band + 1, next),
                point(band, next),
            );
        }
    }
    tris
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_triangle_faces_outward() {
        let meshes = Meshes::new();
        for kind in [MeshKind::Cube, MeshKind::Cylinder, MeshKind::Sphere] {
            let tris = meshes.triangles(kind);
            assert!(!tris.is_empty());
            for [a, b, c] in tris {
                let n = (b - a).cross(&(c - a));
                assert!(n.dot(&((a + b + c) / 3.0)) > 0.0, "{kind:?}");
            }
        }
        assert_eq!(meshes.triangles(MeshKind::Cube).len(), 12);
    }
}
