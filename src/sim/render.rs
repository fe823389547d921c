//! Software rasteriser: flat-shaded triangles, a depth buffer, one directional light.
//!
//! Each body is a unit mesh scaled and placed in the world. Triangles are culled when they
//! face away from the camera, clipped against a near plane, projected with the pinhole
//! model of [`PinholeCamera`], and filled where a pixel's centre falls inside, keeping the
//! nearest surface by interpolated inverse depth (which is linear in screen space).
//! Nothing here allocates once the depth buffer has its size.

use super::camera::PinholeCamera;
use super::mesh::{MeshKind, Meshes};
use nalgebra::{Isometry3, Matrix3, Vector3};

/// One thing to draw: a unit mesh scaled along its own axes, then placed at `pose`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Body {
    /// The unit mesh.
    pub mesh: MeshKind,
    /// Mesh frame to world.
    pub pose: Isometry3<f64>,
    /// Scale along the mesh axes (half extents for a cube, radius/radius/half length for
    /// a cylinder).
    pub scale: Vector3<f64>,
    /// Base colour, linear 0..=1 RGB.
    pub colour: [f32; 3],
}

/// Lighting and background.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Unit vector from the scene toward the light, world frame.
    pub toward_light: Vector3<f64>,
    /// Fraction of the base colour seen by faces turned away from the light.
    pub ambient: f32,
    /// Overall gain on shaded colours.
    pub brightness: f32,
    /// Colour of pixels no surface covers.
    pub background: [u8; 3],
}

/// Distance (m) of the near clipping plane in front of the camera.
const NEAR_CLIP: f32 = 0.01;

/// A vertex after the camera transform: camera-frame position.
type CamVertex = Vector3<f32>;

/// Screen vertex: pixel u, v and inverse depth.
#[derive(Debug, Clone, Copy)]
struct ScreenVertex {
    u: f32,
    v: f32,
    inv_z: f32,
}

/// Scratch for rendering one view at a time (the depth buffer).
#[derive(Debug, Clone)]
pub struct Rasteriser {
    depth: Vec<f32>,
}

impl Rasteriser {
    /// A rasteriser for images of `height × width`.
    pub fn new(height: usize, width: usize) -> Self {
        Self {
            depth: vec![0.0; height * width],
        }
    }

    /// Renders `bodies` through `camera` into `out`, an RGB image of the camera's size
    /// (`height * width * 3` bytes, row-major). Sizes must agree; the caller checks them.
    pub fn render(
        &mut self,
        camera: &PinholeCamera,
        meshes: &Meshes,
        bodies: &[Body],
        lighting: &Lighting,
        out: &mut [u8],
    ) {
        let (w, h) = (camera.intrinsics.width, camera.intrinsics.height);
        debug_assert_eq!(out.len(), w * h * 3);
        debug_assert_eq!(self.depth.len(), w * h);
        for px in out.chunks_exact_mut(3) {
            px.copy_from_slice(&lighting.background);
        }
        self.depth.fill(0.0);

        let view = View::new(camera);
        let light = lighting.toward_light.cast::<f32>();
        for body in bodies {
            let rot = body.pose.rotation.to_rotation_matrix();
            let linear: Matrix3<f32> = (rot.matrix() * Matrix3::from_diagonal(&body.scale)).cast();
            let offset: Vector3<f32> = body.pose.translation.vector.cast();
            for tri in meshes.triangles(body.mesh) {
                let world = tri.map(|v| linear * v + offset);
                let normal = (world[1] - world[0]).cross(&(world[2] - world[0]));
                // Back faces of closed meshes are always hidden behind front faces.
                if normal.dot(&(world[0] - view.eye)) >= 0.0 {
                    continue;
                }
                let Some(normal) = normal.try_normalize(1e-12) else {
                    continue;
                };
                let shade =
                    lighting.ambient + (1.0 - lighting.ambient) * normal.dot(&light).max(0.0);
                let gain = 255.0 * shade * lighting.brightness;
                let colour = body
                    .colour
                    .map(|c| (c * gain).clamp(0.0, 255.0).round() as u8);
                let cam = world.map(|p| view.rotation * p + view.translation);
                self.clipped_triangle(&view, cam, colour, out);
            }
        }
    }

    /// Clips a camera-frame triangle against the near plane and fills what remains.
    fn clipped_triangle(
        &mut self,
        view: &View,
        cam: [CamVertex; 3],
        colour: [u8; 3],
        out: &mut [u8],
    ) {
        let mut poly = [CamVertex::zeros(); 4];
        let mut n = 0;
        for i in 0..3 {
            let (a, b) = (cam[i], cam[(i + 1) % 3]);
            let (a_in, b_in) = (a.z >= NEAR_CLIP, b.z >= NEAR_CLIP);
            if a_in {
                poly[n] = a;
                n += 1;
            }
            if a_in != b_in {
                let t = (NEAR_CLIP - a.z) / (b.z - a.z);
                poly[n] = a + (b - a) * t;
                n += 1;
            }
        }
        if n < 3 {
            return;
        }
        let s = poly.map(|p| view.to_screen(p));
        self.fill(view, [s[0], s[1], s[2]], colour, out);
        if n == 4 {
            self.fill(view, [s[0], s[2], s[3]], colour, out);
        }
    }

    /// Fills the pixels whose centres lie inside the screen triangle and that are nearer
    /// than what is already drawn.
    fn fill(&mut self, view: &View, s: [ScreenVertex; 3], colour: [u8; 3], out: &mut [u8]) {
        let area = edge(&s[0], &s[1], s[2].u, s[2].v);
        if area.abs() < 1e-9 {
            return;
        }
        let inv_area = 1.0 / area;
        let (w, h) = (view.width as f32, view.height as f32);
        let min_u = s.iter().map(|p| p.u).fold(f32::INFINITY, f32::min);
        let max_u = s.iter().map(|p| p.u).fold(f32::NEG_INFINITY, f32::max);
        let min_v = s.iter().map(|p| p.v).fold(f32::INFINITY, f32::min);
        let max_v = s.iter().map(|p| p.v).fold(f32::NEG_INFINITY, f32::max);
        // Pixel i is sampled at its centre i + 0.5.
        let x0 = (min_u - 0.5).ceil().clamp(0.0, w) as usize;
        let x1 = (max_u - 0.5).floor().clamp(-1.0, w - 1.0);
        let y0 = (min_v - 0.5).ceil().clamp(0.0, h) as usize;
        let y1 = (max_v - 0.5).floor().clamp(-1.0, h - 1.0);
        if x1 < 0.0 || y1 < 0.0 {
            return;
        }
        let (x1, y1) = (x1 as usize, y1 as usize);
        for y in y0..=y1 {
            let pv = y as f32 + 0.5;
            let row = y * view.width;
            for x in x0..=x1 {
                let pu = x as f32 + 0.5;
                let b0 = edge(&s[1], &s[2], pu, pv) * inv_area;
                let b1 = edge(&s[2], &s[0], pu, pv) * inv_area;
                let b2 = 1.0 - b0 - b1;
                if b0 < 0.0 || b1 < 0.0 || b2 < 0.0 {
                    continue;
                }
                let inv_z = b0 * s[0].inv_z + b1 * s[1].inv_z + b2 * s[2].inv_z;
                let idx = row + x;
                if inv_z > self.depth[idx] {
                    self.depth[idx] = inv_z;
                    out[3 * idx..3 * idx + 3].copy_from_slice(&colour);
                }
            }
        }
    }
}

/// Twice the signed area of (a, b, p): positive when p is left of a→b in pixel axes.
fn edge(a: &ScreenVertex, b: &ScreenVertex, pu: f32, pv: f32) -> f32 {
    (b.u - a.u) * (pv - a.v) - (b.v - a.v) * (pu - a.u)
}

/// A camera reduced to what the inner loops need, in f32.
struct View {
    rotation: Matrix3<f32>,
    translation: Vector3<f32>,
    eye: Vector3<f32>,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    width: usize,
    height: usize,
}

impl View {
    fn new(camera: &PinholeCamera) -> Self {
        let k = &camera.intrinsics;
        Self {
            rotation: camera
                .world_to_camera
                .rotation
                .to_rotation_matrix()
                .matrix()
                .cast(),
            translation: camera.world_to_camera.translation.vector.cast(),
            eye: camera.eye().coords.cast(),
            fx: k.fx as f32,
            fy: k.fy as f32,
            cx: k.cx as f32,
            cy: k.cy as f32,
            width: k.width,
            height: k.height,
        }
    }

    fn to_screen(&self, p: CamVertex) -> ScreenVertex {
        let inv_z = 1.0 / p.z;
        ScreenVertex {
            u: self.fx * p.x * inv_z + self.cx,
            v: self.fy * p.y * inv_z + self.cy,
            inv_z,
        }
    }
}
