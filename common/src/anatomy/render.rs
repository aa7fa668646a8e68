//! A picture of an anatomy a person can check at a glance: three orthogonal projections of the
//! region of interest (lumen in grey by depth fraction, polyp red, goal voxels green), with the
//! centerline (blue), the scope position (yellow) and its axis (magenta, 50 mm) drawn on top.

use std::io::BufWriter;
use std::path::Path;

use nalgebra::{Vector3, Vector4};

use super::Anatomy;
use crate::error::{ModelError, Result};
use crate::volume::{LUMEN, POLYP};

struct Canvas {
    w: usize,
    h: usize,
    px: Vec<[u8; 3]>,
}

impl Canvas {
    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            self.px[y as usize * self.w + x as usize] = c;
        }
    }
    fn disk(&mut self, x: f64, y: f64, r: f64, c: [u8; 3]) {
        let ri = r.ceil() as i64;
        for dy in -ri..=ri {
            for dx in -ri..=ri {
                if (dx * dx + dy * dy) as f64 <= r * r {
                    self.set(x.round() as i64 + dx, y.round() as i64 + dy, c);
                }
            }
        }
    }
    fn line(&mut self, a: (f64, f64), b: (f64, f64), c: [u8; 3]) {
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            self.disk(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, 0.8, c);
        }
    }
}

/// The largest picture [`render_png`] draws (192 MiB of pixels).
const MAX_PIXELS: usize = 1 << 26;

/// Renders the anatomy to a PNG file.
pub fn render_png(anatomy: &Anatomy, path: &Path) -> Result<()> {
    let g = &anatomy.crop.grid;
    let cls = &anatomy.crop.classes;
    let d = g.dims;
    let scale = if d.iter().max().copied().unwrap_or(1) < 300 {
        2
    } else {
        1
    };
    // Panels: (horizontal axis, vertical axis, projected axis).
    let panels = [(0usize, 1usize, 2usize), (0, 2, 1), (1, 2, 0)];
    let gap = 8;
    let width = panels.iter().map(|p| d[p.0] * scale).sum::<usize>() + gap * 4;
    let height = panels.iter().map(|p| d[p.1] * scale).max().unwrap_or(1) + gap * 2;
    // A crop may be long and thin (a blob's dimensions are only bounded by their product):
    // its picture is refused past 2^26 pixels rather than allocated.
    if width.checked_mul(height).is_none_or(|n| n > MAX_PIXELS) {
        return Err(ModelError::Write {
            path: path.to_path_buf(),
            reason: format!(
                "a {width} x {height} picture of the crop {d:?} is too large (at most \
                 {MAX_PIXELS} pixels)"
            ),
        });
    }
    let mut cv = Canvas {
        w: width,
        h: height,
        px: vec![[16, 16, 24]; width * height],
    };
    let mut goal = vec![false; g.len()];
    for v in &anatomy.goals {
        if let Some(i) = anatomy.to_crop(*v) {
            goal[i] = true;
        }
    }
    let inv = g.affine.try_inverse().ok_or_else(|| ModelError::Write {
        path: path.to_path_buf(),
        reason: "singular affine".into(),
    })?;
    let to_index = |w: [f64; 3]| {
        let v = inv * Vector4::new(w[0], w[1], w[2], 1.0);
        [v[0], v[1], v[2]]
    };
    let mut x0 = gap;
    for &(ha, va, pa) in &panels {
        let (pw, ph) = (d[ha], d[va]);
        for u in 0..pw {
            for v in 0..ph {
                let (mut lumen, mut polyp, mut gl) = (0usize, false, false);
                for t in 0..d[pa] {
                    let mut c = [0usize; 3];
                    c[ha] = u;
                    c[va] = v;
                    c[pa] = t;
                    let i = g.index(c[0], c[1], c[2]);
                    match cls[i] {
                        LUMEN => lumen += 1,
                        POLYP => polyp = true,
                        _ => {}
                    }
                    gl |= goal[i];
                }
                let colour = if polyp {
                    [230, 40, 40]
                } else if gl {
                    [60, 220, 90]
                } else if lumen > 0 {
                    let f = (lumen as f64 / d[pa] as f64).sqrt();
                    let l = (70.0 + 170.0 * f.min(1.0)) as u8;
                    [l, l, l]
                } else {
                    [16, 16, 24]
                };
                for sy in 0..scale {
                    for sx in 0..scale {
                        // Vertical axis drawn upwards.
                        let py = gap + (ph - 1 - v) * scale + sy;
                        cv.set((x0 + u * scale + sx) as i64, py as i64, colour);
                    }
                }
            }
        }
        let project = |w: [f64; 3]| {
            let c = to_index(w);
            (
                x0 as f64 + (c[ha] + 0.5) * scale as f64,
                gap as f64 + (ph as f64 - 1.0 - c[va] + 0.5) * scale as f64,
            )
        };
        for p in &anatomy.centerline {
            let (x, y) = project(*p);
            cv.disk(x, y, 1.0, [70, 130, 255]);
        }
        let sp = anatomy.scope.position;
        let dir = Vector3::from(anatomy.scope.direction());
        let tip = Vector3::from(sp) + dir * 50.0;
        cv.line(project(sp), project(tip.into()), [230, 60, 230]);
        let (x, y) = project(sp);
        cv.disk(x, y, 4.0, [255, 220, 40]);
        x0 += pw * scale + gap;
    }
    let file = std::fs::File::create(path).map_err(|e| ModelError::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width as u32, height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let werr = |e: png::EncodingError| ModelError::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let mut writer = enc.write_header().map_err(werr)?;
    let data: Vec<u8> = cv.px.iter().flatten().copied().collect();
    writer.write_image_data(&data).map_err(werr)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A long, thin crop (as a blob may declare) is refused with a message, not drawn on a
    /// canvas of its length squared (which overflows or exhausts memory).
    #[test]
    fn a_picture_too_large_is_refused() {
        let mut a = crate::anatomy::synthetic::build(0).unwrap();
        let n = 1usize << 22;
        a.crop.grid.dims = [1, n, 1];
        a.crop.classes = vec![LUMEN; n];
        let out = std::env::temp_dir().join(format!("dexopt-render-{}.png", std::process::id()));
        let e = render_png(&a, &out).unwrap_err().to_string();
        assert!(e.contains("too large"), "{e}");
        assert!(!out.exists());
    }
}
