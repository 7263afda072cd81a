//! Pixel rectangles and the projective mapping from camera to projector.
//!
//! Coordinates are continuous pixel coordinates: pixel `(i, j)` covers
//! `[i, i+1) x [j, j+1)`, its centre is `(i + 0.5, j + 0.5)`. The material's
//! surface is parametrised by camera sensor coordinates (full sensor, not
//! the ROI), so scattering widths are in camera pixels.

use serde::{Deserialize, Serialize};

/// An axis-aligned pixel rectangle.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rect {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

impl Rect {
    pub fn new(x: usize, y: usize, width: usize, height: usize) -> Self {
        Rect {
            x,
            y,
            width,
            height,
        }
    }

    pub fn fits_in(&self, width: usize, height: usize) -> bool {
        self.width > 0
            && self.height > 0
            && self.x.checked_add(self.width).is_some_and(|r| r <= width)
            && self.y.checked_add(self.height).is_some_and(|b| b <= height)
    }

    pub fn area(&self) -> usize {
        self.width * self.height
    }
}

/// A planar projective map `p -> H p` in homogeneous coordinates.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Homography {
    pub m: [[f64; 3]; 3],
}

impl Homography {
    pub fn identity() -> Self {
        Homography {
            m: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        }
    }

    /// The affine map taking rectangle `from` onto rectangle `to` (corner to
    /// corner, axis-aligned).
    pub fn rect_to_rect(from: (f64, f64, f64, f64), to: (f64, f64, f64, f64)) -> Self {
        let (fx, fy, fw, fh) = from;
        let (tx, ty, tw, th) = to;
        let sx = tw / fw;
        let sy = th / fh;
        Homography {
            m: [
                [sx, 0.0, tx - sx * fx],
                [0.0, sy, ty - sy * fy],
                [0.0, 0.0, 1.0],
            ],
        }
    }

    /// Rotation by `degrees` (counter-clockwise in pixel coordinates, where y
    /// points down) about `(cx, cy)`.
    pub fn rotation_about(degrees: f64, cx: f64, cy: f64) -> Self {
        let (s, c) = degrees.to_radians().sin_cos();
        Homography {
            m: [
                [c, -s, cx - c * cx + s * cy],
                [s, c, cy - s * cx - c * cy],
                [0.0, 0.0, 1.0],
            ],
        }
    }

    /// `self` after `first`: `(self ∘ first)(p) = self(first(p))`.
    pub fn after(&self, first: &Homography) -> Homography {
        let a = &self.m;
        let b = &first.m;
        let mut m = [[0.0; 3]; 3];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        Homography { m }
    }

    /// Map a point; `None` where it goes to infinity or behind the centre of
    /// projection (w <= 0).
    pub fn apply(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let m = &self.m;
        let w = m[2][0] * x + m[2][1] * y + m[2][2];
        if w.is_nan() || w <= 1e-12 {
            return None;
        }
        Some((
            (m[0][0] * x + m[0][1] * y + m[0][2]) / w,
            (m[1][0] * x + m[1][1] * y + m[1][2]) / w,
        ))
    }

    pub fn determinant(&self) -> f64 {
        let m = &self.m;
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    }

    /// The inverse map, `None` if singular.
    pub fn inverse(&self) -> Option<Homography> {
        let d = self.determinant();
        if !d.is_finite() || d.abs() < 1e-15 {
            return None;
        }
        let m = &self.m;
        let cof = |r0: usize, r1: usize, c0: usize, c1: usize| {
            m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0]
        };
        let inv = [
            [
                cof(1, 2, 1, 2) / d,
                -cof(0, 2, 1, 2) / d,
                cof(0, 1, 1, 2) / d,
            ],
            [
                -cof(1, 2, 0, 2) / d,
                cof(0, 2, 0, 2) / d,
                -cof(0, 1, 0, 2) / d,
            ],
            [
                cof(1, 2, 0, 1) / d,
                -cof(0, 2, 0, 1) / d,
                cof(0, 1, 0, 1) / d,
            ],
        ];
        Some(Homography { m: inv })
    }

    pub fn is_finite(&self) -> bool {
        self.m.iter().flatten().all(|v| v.is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rect_to_rect_maps_corners() {
        let h = Homography::rect_to_rect((10.0, 20.0, 100.0, 50.0), (0.0, 0.0, 200.0, 200.0));
        assert_eq!(h.apply(10.0, 20.0), Some((0.0, 0.0)));
        assert_eq!(h.apply(110.0, 70.0), Some((200.0, 200.0)));
    }

    #[test]
    fn inverse_round_trips() {
        let h = Homography::rotation_about(3.0, 50.0, 40.0).after(&Homography::rect_to_rect(
            (0.0, 0.0, 10.0, 10.0),
            (5.0, 7.0, 13.0, 11.0),
        ));
        let mut h = h;
        h.m[2][0] = 1e-4;
        let inv = h.inverse().expect("invertible");
        let (u, v) = h.apply(3.0, 4.0).expect("finite");
        let (x, y) = inv.apply(u, v).expect("finite");
        assert!((x - 3.0).abs() < 1e-9 && (y - 4.0).abs() < 1e-9);
    }

    #[test]
    fn rotation_keeps_centre_and_turns_axes() {
        let r = Homography::rotation_about(90.0, 5.0, 5.0);
        let (x, y) = r.apply(5.0, 5.0).expect("finite");
        assert!((x - 5.0).abs() < 1e-12 && (y - 5.0).abs() < 1e-12);
        let (x, y) = r.apply(6.0, 5.0).expect("finite");
        assert!((x - 5.0).abs() < 1e-12 && (y - 6.0).abs() < 1e-12);
    }

    #[test]
    fn singular_has_no_inverse() {
        let h = Homography {
            m: [[1.0, 2.0, 0.0], [2.0, 4.0, 0.0], [0.0, 0.0, 1.0]],
        };
        assert!(h.inverse().is_none());
    }
}
