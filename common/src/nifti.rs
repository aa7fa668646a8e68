//! NIfTI-1 label maps (`.nii`, `.nii.gz`): reading with sform / qform / pixdim affines and any
//! integer or float datatype, and writing (uint8 / int16 / int32, sform and qform).

use std::borrow::Cow;
use std::io::{Read, Write};
use std::path::Path;

use flate2::Compression;
use flate2::read::MultiGzDecoder;
use flate2::write::GzEncoder;
use nalgebra::{Matrix3, Matrix4};

use crate::error::{ModelError, Result};
use crate::volume::{Grid, LabelVolume};

const HEADER: usize = 348;

fn malformed(path: &Path, reason: impl Into<String>) -> ModelError {
    ModelError::Malformed {
        format: "NIfTI",
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Bytes a gzip stream may hold past what its header says the data need. A stream is
/// inflated only up to that much more, so a small file cannot expand into gigabytes, and one
/// that fits is read to its end, where gzip's checksum is verified.
pub(crate) const GZIP_SLACK: usize = 1 << 20;

/// The most bytes a header may ask to skip before the voxels (NIfTI extensions, NRRD `byte
/// skip`): 64 MiB, far above any real extension or skipped header.
pub(crate) const MAX_SKIP: usize = 1 << 26;

/// Millimetres per unit of a NIfTI `xyzt_units` spatial code (its low three bits): unknown
/// is taken as mm, as every scanner writes mm.
fn units_to_mm(path: &Path, xyzt_units: u8) -> Result<f64> {
    match xyzt_units & 7 {
        0 | 2 => Ok(1.0),
        1 => Ok(1000.0),
        3 => Ok(1e-3),
        code => Err(malformed(
            path,
            format!("xyzt_units spatial code {code} is not metres, millimetres or microns"),
        )),
    }
}

/// Whether bytes start with the gzip magic.
fn is_gzip(raw: &[u8]) -> bool {
    raw.starts_with(&[0x1f, 0x8b])
}

/// A file's content, gunzipped when it starts with the gzip magic, at most `limit` bytes of
/// it (see [`GZIP_SLACK`]).
pub(crate) fn read_maybe_gz<'a>(path: &Path, raw: &'a [u8], limit: usize) -> Result<Cow<'a, [u8]>> {
    if is_gzip(raw) {
        let mut out = Vec::new();
        MultiGzDecoder::new(raw)
            .take(limit as u64)
            .read_to_end(&mut out)
            .map_err(|e| ModelError::Malformed {
                format: "gzip",
                path: path.to_path_buf(),
                reason: format!("corrupt or truncated gzip stream: {e}"),
            })?;
        Ok(Cow::Owned(out))
    } else {
        Ok(Cow::Borrowed(&raw[..raw.len().min(limit)]))
    }
}

struct Reader<'a> {
    b: &'a [u8],
    big: bool,
}

impl Reader<'_> {
    fn i16(&self, o: usize) -> i16 {
        let a = [self.b[o], self.b[o + 1]];
        if self.big {
            i16::from_be_bytes(a)
        } else {
            i16::from_le_bytes(a)
        }
    }
    fn i32(&self, o: usize) -> i32 {
        let a = [self.b[o], self.b[o + 1], self.b[o + 2], self.b[o + 3]];
        if self.big {
            i32::from_be_bytes(a)
        } else {
            i32::from_le_bytes(a)
        }
    }
    fn f32(&self, o: usize) -> f64 {
        f64::from(f32::from_bits(self.i32(o) as u32))
    }
}

/// Decodes `count` values of a numeric type from bytes.
pub(crate) fn decode_values(
    data: &[u8],
    count: usize,
    kind: ValueType,
    big: bool,
) -> std::result::Result<Vec<i64>, String> {
    let size = kind.size();
    if data.len() < count * size {
        return Err(format!(
            "truncated: data holds {} bytes, {} voxels of {} bytes need {}",
            data.len(),
            count,
            size,
            count * size
        ));
    }
    let mut out = Vec::with_capacity(count);
    for c in data[..count * size].chunks_exact(size) {
        let mut a = [0u8; 8];
        a[..size].copy_from_slice(c);
        if big {
            a[..size].reverse();
        }
        let v = match kind {
            ValueType::U8 => i64::from(a[0]),
            ValueType::I8 => i64::from(a[0] as i8),
            ValueType::I16 => i64::from(i16::from_le_bytes([a[0], a[1]])),
            ValueType::U16 => i64::from(u16::from_le_bytes([a[0], a[1]])),
            ValueType::I32 => i64::from(i32::from_le_bytes([a[0], a[1], a[2], a[3]])),
            ValueType::U32 => i64::from(u32::from_le_bytes([a[0], a[1], a[2], a[3]])),
            ValueType::I64 => i64::from_le_bytes(a),
            ValueType::U64 => {
                let u = u64::from_le_bytes(a);
                i64::try_from(u).map_err(|_| format!("label {u} does not fit in 63 bits"))?
            }
            ValueType::F32 => float_label(f64::from(f32::from_le_bytes([a[0], a[1], a[2], a[3]])))?,
            ValueType::F64 => float_label(f64::from_le_bytes(a))?,
        };
        out.push(v);
    }
    Ok(out)
}

pub(crate) fn float_label(v: f64) -> std::result::Result<i64, String> {
    if v.is_finite() && v.fract() == 0.0 && v.abs() < 9e15 {
        Ok(v as i64)
    } else {
        Err(format!("label value {v} is not an integer"))
    }
}

/// Numeric voxel types shared by NIfTI and NRRD.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ValueType {
    U8,
    I8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl ValueType {
    pub fn size(self) -> usize {
        match self {
            ValueType::U8 | ValueType::I8 => 1,
            ValueType::I16 | ValueType::U16 => 2,
            ValueType::I32 | ValueType::U32 | ValueType::F32 => 4,
            ValueType::I64 | ValueType::U64 | ValueType::F64 => 8,
        }
    }

    /// Whether an integer value can be stored in this type (a float type holds any label
    /// [`float_label`] accepts).
    pub fn holds(self, v: i64) -> bool {
        match self {
            ValueType::U8 => u8::try_from(v).is_ok(),
            ValueType::I8 => i8::try_from(v).is_ok(),
            ValueType::I16 => i16::try_from(v).is_ok(),
            ValueType::U16 => u16::try_from(v).is_ok(),
            ValueType::I32 => i32::try_from(v).is_ok(),
            ValueType::U32 => u32::try_from(v).is_ok(),
            ValueType::U64 => v >= 0,
            ValueType::I64 | ValueType::F32 | ValueType::F64 => true,
        }
    }

    fn from_nifti(code: i16) -> Option<Self> {
        Some(match code {
            2 => ValueType::U8,
            4 => ValueType::I16,
            8 => ValueType::I32,
            16 => ValueType::F32,
            64 => ValueType::F64,
            256 => ValueType::I8,
            512 => ValueType::U16,
            768 => ValueType::U32,
            1024 => ValueType::I64,
            1280 => ValueType::U64,
            _ => return None,
        })
    }
}

/// Reads a NIfTI-1 label map.
pub fn read(path: &Path) -> Result<LabelVolume> {
    let raw = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
    // The header first; the voxel data once the header has said how much there is.
    let bytes = read_maybe_gz(path, &raw, HEADER)?;
    if bytes.len() < HEADER {
        return Err(malformed(
            path,
            format!(
                "file is {} bytes, shorter than the 348-byte header",
                bytes.len()
            ),
        ));
    }
    let le = i32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
    let be = i32::from_be_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
    let big = if le == 348 {
        false
    } else if be == 348 {
        true
    } else if le == 540 || be == 540 {
        return Err(ModelError::Unsupported {
            format: "NIfTI",
            path: path.to_path_buf(),
            reason: "NIfTI-2 is not supported; save as NIfTI-1".into(),
        });
    } else {
        return Err(malformed(
            path,
            "sizeof_hdr is not 348 (not a NIfTI-1 file)",
        ));
    };
    let r = Reader { b: &bytes, big };
    let magic = &bytes[344..348];
    if magic == b"ni1\0" {
        return Err(ModelError::Unsupported {
            format: "NIfTI",
            path: path.to_path_buf(),
            reason: "two-file (.hdr/.img) NIfTI is not supported; save as a single .nii".into(),
        });
    }
    if magic != b"n+1\0" {
        return Err(malformed(path, "bad magic (expected 'n+1')"));
    }
    let ndim = r.i16(40);
    if !(3..=7).contains(&ndim) {
        return Err(malformed(
            path,
            format!("dim[0] = {ndim}, a label map needs 3 dimensions"),
        ));
    }
    let mut dims = [0usize; 3];
    for (a, d) in dims.iter_mut().enumerate() {
        let v = r.i16(42 + 2 * a);
        if v <= 0 {
            return Err(malformed(
                path,
                format!("dim[{}] = {v} is not positive", a + 1),
            ));
        }
        *d = v as usize;
    }
    for a in 3..ndim as usize {
        let v = r.i16(42 + 2 * a);
        if v > 1 {
            return Err(malformed(
                path,
                format!(
                    "dim[{}] = {v}: a label map must be 3D (extra dimensions of size 1 only)",
                    a + 1
                ),
            ));
        }
    }
    let code = r.i16(70);
    let kind = ValueType::from_nifti(code).ok_or_else(|| ModelError::Unsupported {
        format: "NIfTI",
        path: path.to_path_buf(),
        reason: format!("datatype {code} is not a supported integer or real type"),
    })?;
    let pixdim: Vec<f64> = (0..8).map(|i| r.f32(76 + 4 * i)).collect();
    let spacing = [pixdim[1].abs(), pixdim[2].abs(), pixdim[3].abs()];
    let vox_offset = r.f32(108);
    if vox_offset.is_nan() || vox_offset < HEADER as f64 || vox_offset.fract() != 0.0 {
        return Err(malformed(
            path,
            format!("vox_offset {vox_offset} is invalid"),
        ));
    }
    // Extensions before the voxels are held in memory with them: bounded, so that a small
    // `.nii.gz` cannot claim an offset that inflates gigabytes before it is found short.
    if vox_offset > MAX_SKIP as f64 {
        return Err(malformed(
            path,
            format!("vox_offset {vox_offset} is past the {MAX_SKIP} bytes allowed for extensions"),
        ));
    }
    // As nifti1_io: a non-finite or zero slope means no scaling, a non-finite intercept 0
    // (nibabel writes NaN for both in unscaled images).
    let slope = r.f32(112);
    let inter = r.f32(116);
    let slope = if slope.is_finite() { slope } else { 0.0 };
    let inter = if inter.is_finite() { inter } else { 0.0 };
    let to_mm = units_to_mm(path, bytes[123])?;
    let qform_code = r.i16(252);
    let sform_code = r.i16(254);
    let affine = if sform_code > 0 {
        let mut m = Matrix4::identity();
        for row in 0..3 {
            for c in 0..4 {
                m[(row, c)] = r.f32(280 + 16 * row + 4 * c);
            }
        }
        m
    } else if qform_code > 0 {
        let (mut b, mut c, mut d) = (r.f32(256), r.f32(260), r.f32(264));
        // As nifti1_io: a quaternion whose (b, c, d) is a unit vector or longer is a
        // 180-degree rotation, normalised (else the rotation would scale the axes).
        let rest = 1.0 - (b * b + c * c + d * d);
        let a = if rest < 1e-7 {
            let n = (b * b + c * c + d * d).sqrt();
            (b, c, d) = (b / n, c / n, d / n);
            0.0
        } else {
            rest.sqrt()
        };
        let rot = Matrix3::new(
            a * a + b * b - c * c - d * d,
            2.0 * (b * c - a * d),
            2.0 * (b * d + a * c),
            2.0 * (b * c + a * d),
            a * a + c * c - b * b - d * d,
            2.0 * (c * d - a * b),
            2.0 * (b * d - a * c),
            2.0 * (c * d + a * b),
            a * a + d * d - c * c - b * b,
        );
        let qfac = if pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let scale = Matrix3::from_diagonal(&nalgebra::Vector3::new(
            spacing[0],
            spacing[1],
            qfac * spacing[2],
        ));
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(rot * scale));
        m[(0, 3)] = r.f32(268);
        m[(1, 3)] = r.f32(272);
        m[(2, 3)] = r.f32(276);
        m
    } else {
        Matrix4::from_diagonal(&nalgebra::Vector4::new(
            spacing[0], spacing[1], spacing[2], 1.0,
        ))
    };
    // The spacing is the world length of each index step, which the distance transforms
    // work in: with an sform that is its column's norm. A header whose pixdim disagrees with
    // its sform (beyond f32 rounding) gets the sform's; a consistent one keeps pixdim's
    // values, so that such files read (and hash) exactly as before this check.
    let spacing = if sform_code > 0 {
        let mut sp = spacing;
        for (a, v) in sp.iter_mut().enumerate() {
            let norm = affine.fixed_view::<3, 1>(0, a).norm();
            if !v.is_finite() || (norm - *v).abs() > 1e-5 * norm {
                *v = norm;
            }
        }
        sp
    } else {
        spacing
    };
    let mut affine = affine;
    for row in 0..3 {
        for col in 0..4 {
            affine[(row, col)] *= to_mm;
        }
    }
    let grid = Grid {
        dims,
        spacing: spacing.map(|s| s * to_mm),
        affine,
    };
    grid.validate().map_err(|e| malformed(path, e))?;
    let off = vox_offset as usize;
    let need = off
        .checked_add(grid.len() * kind.size())
        .ok_or_else(|| malformed(path, format!("vox_offset {vox_offset} is invalid")))?;
    let bytes = read_maybe_gz(path, &raw, need.saturating_add(GZIP_SLACK + 1))?;
    if is_gzip(&raw) && bytes.len() > need.saturating_add(GZIP_SLACK) {
        return Err(malformed(
            path,
            format!("the data run more than {GZIP_SLACK} bytes past the header's voxels"),
        ));
    }
    if off > bytes.len() {
        return Err(malformed(path, "truncated: no voxel data after the header"));
    }
    let mut labels =
        decode_values(&bytes[off..], grid.len(), kind, big).map_err(|e| malformed(path, e))?;
    if slope != 0.0 && (slope != 1.0 || inter != 0.0) {
        for v in &mut labels {
            let s = slope * *v as f64 + inter;
            *v = float_label(s).map_err(|e| malformed(path, format!("after scl_slope: {e}")))?;
        }
    }
    Ok(LabelVolume { grid, labels })
}

/// Writes a NIfTI-1 label map; gzip-compressed when the path ends in `.gz`.
pub fn write(path: &Path, vol: &LabelVolume) -> Result<()> {
    let (min, max) = vol
        .labels
        .iter()
        .fold((i64::MAX, i64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let (code, bitpix, size): (i16, i16, usize) = if min >= 0 && max <= 255 {
        (2, 8, 1)
    } else if min >= i64::from(i16::MIN) && max <= i64::from(i16::MAX) {
        (4, 16, 2)
    } else if min >= i64::from(i32::MIN) && max <= i64::from(i32::MAX) {
        (8, 32, 4)
    } else {
        return Err(ModelError::Write {
            path: path.to_path_buf(),
            reason: "labels do not fit in 32 bits".into(),
        });
    };
    let g = &vol.grid;
    let mut h = vec![0u8; 352];
    let put_i16 = |h: &mut Vec<u8>, o: usize, v: i16| h[o..o + 2].copy_from_slice(&v.to_le_bytes());
    let put_f32 = |h: &mut Vec<u8>, o: usize, v: f64| {
        h[o..o + 4].copy_from_slice(&(v as f32).to_le_bytes());
    };
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    put_i16(&mut h, 40, 3);
    for a in 0..3 {
        let d = i16::try_from(g.dims[a]).map_err(|_| ModelError::Write {
            path: path.to_path_buf(),
            reason: format!("dimension {} exceeds NIfTI-1's 32767", g.dims[a]),
        })?;
        put_i16(&mut h, 42 + 2 * a, d);
    }
    for a in 3..7 {
        put_i16(&mut h, 42 + 2 * a, 1);
    }
    put_i16(&mut h, 70, code);
    put_i16(&mut h, 72, bitpix);
    put_f32(&mut h, 76, 1.0);
    for a in 0..3 {
        put_f32(&mut h, 80 + 4 * a, g.spacing[a]);
    }
    put_f32(&mut h, 108, 352.0);
    h[123] = 2; // xyzt_units: mm
    let desc = b"dexopt label map";
    h[148..148 + desc.len()].copy_from_slice(desc);
    // qform only for axis-aligned positive-diagonal affines (identity rotation).
    let lin = g.affine.fixed_view::<3, 3>(0, 0);
    let axis_aligned = (0..3).all(|r| (0..3).all(|c| r == c || lin[(r, c)] == 0.0))
        && (0..3).all(|a| lin[(a, a)] > 0.0);
    if axis_aligned {
        put_i16(&mut h, 252, 2);
        put_f32(&mut h, 268, g.affine[(0, 3)]);
        put_f32(&mut h, 272, g.affine[(1, 3)]);
        put_f32(&mut h, 276, g.affine[(2, 3)]);
    }
    put_i16(&mut h, 254, 2);
    for r in 0..3 {
        for c in 0..4 {
            put_f32(&mut h, 280 + 16 * r + 4 * c, g.affine[(r, c)]);
        }
    }
    h[344..348].copy_from_slice(b"n+1\0");
    let mut data = Vec::with_capacity(vol.labels.len() * size);
    for &v in &vol.labels {
        match size {
            1 => data.push(v as u8),
            2 => data.extend_from_slice(&(v as i16).to_le_bytes()),
            _ => data.extend_from_slice(&(v as i32).to_le_bytes()),
        }
    }
    h.extend_from_slice(&data);
    write_maybe_gz(path, &h)
}

pub(crate) fn write_maybe_gz(path: &Path, bytes: &[u8]) -> Result<()> {
    let out = if path.extension().is_some_and(|e| e == "gz") {
        gzip(bytes)
    } else {
        bytes.to_vec()
    };
    std::fs::write(path, out).map_err(|e| ModelError::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// `bytes` as a gzip stream (level 6), in memory.
pub(crate) fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut enc = GzEncoder::new(Vec::new(), Compression::new(6));
    enc.write_all(bytes).expect("in-memory write");
    enc.finish().expect("in-memory write")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh directory for one test's files.
    fn test_dir(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("dexopt-nifti-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn sample() -> LabelVolume {
        let dims = [5, 4, 3];
        let mut affine = Matrix4::identity();
        affine[(0, 0)] = 0.5;
        affine[(1, 1)] = 0.75;
        affine[(2, 2)] = 2.0;
        affine[(0, 3)] = -10.0;
        affine[(2, 3)] = 3.5;
        LabelVolume {
            grid: Grid {
                dims,
                spacing: [0.5, 0.75, 2.0],
                affine,
            },
            labels: (0..60).map(|i| (i % 7) as i64).collect(),
        }
    }

    #[test]
    fn round_trip_plain_and_gzip() {
        let dir = test_dir("rt");
        for name in ["a.nii", "a.nii.gz"] {
            let p = dir.join(name);
            let v = sample();
            write(&p, &v).unwrap();
            assert_eq!(read(&p).unwrap(), v);
        }
        let mut v = sample();
        v.labels[3] = 1000;
        let p = dir.join("wide.nii");
        write(&p, &v).unwrap();
        assert_eq!(read(&p).unwrap(), v);
    }

    /// A gzip stream is inflated only up to `GZIP_SLACK` bytes past the voxels: a file under
    /// 200 KB that expands into 64 MB is refused after ~1 MB, and the gzip trailer is still
    /// verified for a stream of the right length.
    #[test]
    fn gzip_streams_are_inflated_only_as_far_as_the_voxels() {
        let dir = test_dir("bomb");
        let p = dir.join("plain.nii");
        write(&p, &sample()).unwrap();
        let mut full = std::fs::read(&p).unwrap();
        let pz = dir.join("bomb.nii.gz");
        let mut bomb = full.clone();
        bomb.resize(full.len() + (64 << 20), 0);
        let z = gzip(&bomb);
        assert!(z.len() < 200_000, "{} bytes", z.len());
        std::fs::write(&pz, &z).unwrap();
        let e = read(&pz).unwrap_err().to_string();
        assert!(e.contains("past the header's voxels"), "{e}");
        // Within the slack: read, as before.
        full.resize(full.len() + 1000, 0);
        std::fs::write(&pz, gzip(&full)).unwrap();
        assert_eq!(read(&pz).unwrap(), sample());
        // A corrupt checksum is still found.
        let mut z = gzip(&full);
        let n = z.len();
        z[n - 8] ^= 1;
        std::fs::write(&pz, &z).unwrap();
        assert!(read(&pz).unwrap_err().to_string().contains("gzip"));
    }

    #[test]
    fn truncated_and_garbage_files_are_errors() {
        let dir = test_dir("bad");
        let p = dir.join("t.nii");
        write(&p, &sample()).unwrap();
        let full = std::fs::read(&p).unwrap();
        for cut in [0, 10, 347, 352, full.len() - 1] {
            std::fs::write(&p, &full[..cut]).unwrap();
            let e = read(&p).unwrap_err().to_string();
            assert!(e.contains("NIfTI") || e.contains("truncated"), "{cut}: {e}");
        }
        // A truncated gzip stream.
        let pz = dir.join("t.nii.gz");
        write(&pz, &sample()).unwrap();
        let z = std::fs::read(&pz).unwrap();
        std::fs::write(&pz, &z[..z.len() / 2]).unwrap();
        assert!(read(&pz).is_err());
        // A 4D volume is refused.
        let mut bad = full.clone();
        bad[40..42].copy_from_slice(&4i16.to_le_bytes());
        bad[48..50].copy_from_slice(&2i16.to_le_bytes());
        std::fs::write(&p, &bad).unwrap();
        assert!(read(&p).unwrap_err().to_string().contains("3D"));
        // Non-integer float labels are refused.
        let mut f = full[..352].to_vec();
        f[70..72].copy_from_slice(&16i16.to_le_bytes());
        f.extend((0..60).flat_map(|i| (i as f32 * 0.5).to_le_bytes()));
        std::fs::write(&p, &f).unwrap();
        assert!(read(&p).unwrap_err().to_string().contains("not an integer"));
        assert!(
            read(&dir.join("missing.nii"))
                .unwrap_err()
                .to_string()
                .contains("cannot read")
        );
    }

    /// A header whose pixdim disagrees with its sform gets the sform's spacing (the world
    /// length of each index step, which the distance transforms work in).
    #[test]
    fn spacing_follows_the_sform_over_pixdim() {
        let dir = test_dir("px");
        let p = dir.join("px.nii");
        write(&p, &sample()).unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        // pixdim[1..=3] := 1, 1, 1 (the sform keeps 0.5, 0.75, 2).
        for a in 0..3 {
            bytes[80 + 4 * a..84 + 4 * a].copy_from_slice(&1f32.to_le_bytes());
        }
        std::fs::write(&p, &bytes).unwrap();
        let v = read(&p).unwrap();
        assert_eq!(v.grid.spacing, [0.5, 0.75, 2.0]);
        assert_eq!(v.grid.affine, sample().grid.affine);
    }

    #[test]
    fn big_endian_and_qform_are_read() {
        let dir = test_dir("be");
        // Build a big-endian int16 header by hand with only a qform (90 degrees about z).
        let mut h = vec![0u8; 352];
        h[0..4].copy_from_slice(&348i32.to_be_bytes());
        for (i, d) in [3i16, 2, 3, 1, 1, 1, 1, 1].iter().enumerate() {
            h[40 + 2 * i..42 + 2 * i].copy_from_slice(&d.to_be_bytes());
        }
        h[70..72].copy_from_slice(&4i16.to_be_bytes());
        h[72..74].copy_from_slice(&16i16.to_be_bytes());
        for (i, p) in [1.0f32, 2.0, 3.0, 1.0].iter().enumerate() {
            h[76 + 4 * i..80 + 4 * i].copy_from_slice(&p.to_be_bytes());
        }
        h[108..112].copy_from_slice(&352f32.to_be_bytes());
        h[252..254].copy_from_slice(&1i16.to_be_bytes());
        let s = std::f32::consts::FRAC_1_SQRT_2;
        h[264..268].copy_from_slice(&s.to_be_bytes()); // quatern_d: rotation about z by 90 deg
        h[268..272].copy_from_slice(&5f32.to_be_bytes());
        h[344..348].copy_from_slice(b"n+1\0");
        for v in 0..6i16 {
            h.extend_from_slice(&(v - 2).to_be_bytes());
        }
        let p = dir.join("be.nii");
        std::fs::write(&p, &h).unwrap();
        let v = read(&p).unwrap();
        assert_eq!(v.labels, vec![-2, -1, 0, 1, 2, 3]);
        assert_eq!(v.grid.dims, [2, 3, 1]);
        // index (1,0,0) -> x axis rotated onto +y, scaled by pixdim[1] = 2.
        let w = v.grid.to_world([1.0, 0.0, 0.0]);
        assert!(
            (w[0] - 5.0).abs() < 1e-6 && (w[1] - 2.0).abs() < 1e-6,
            "{w:?}"
        );
    }

    /// The header of `sample()` as written, for edits.
    fn sample_bytes(dir: &Path) -> Vec<u8> {
        let p = dir.join("sample.nii");
        write(&p, &sample()).unwrap();
        std::fs::read(&p).unwrap()
    }

    fn read_bytes(dir: &Path, name: &str, bytes: &[u8]) -> Result<LabelVolume> {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        read(&p)
    }

    /// nibabel writes NaN for `scl_slope` and `scl_inter` of unscaled images: as in
    /// nifti1_io, a non-finite slope means no scaling and a non-finite intercept 0.
    #[test]
    fn non_finite_scaling_means_none() {
        let dir = test_dir("nan-slope");
        let base = sample_bytes(&dir);
        for (slope, inter) in [(f32::NAN, f32::NAN), (f32::INFINITY, 3.0), (0.0, f32::NAN)] {
            let mut b = base.clone();
            b[112..116].copy_from_slice(&slope.to_le_bytes());
            b[116..120].copy_from_slice(&inter.to_le_bytes());
            assert_eq!(
                read_bytes(&dir, "s.nii", &b).unwrap(),
                sample(),
                "{slope} {inter}"
            );
        }
        // A finite slope with a NaN intercept scales with intercept 0.
        let mut b = base.clone();
        b[112..116].copy_from_slice(&2f32.to_le_bytes());
        b[116..120].copy_from_slice(&f32::NAN.to_le_bytes());
        let v = read_bytes(&dir, "s.nii", &b).unwrap();
        assert_eq!(
            v.labels,
            sample().labels.iter().map(|l| 2 * l).collect::<Vec<_>>()
        );
    }

    /// Spatial units (`xyzt_units`, low three bits) are converted to mm; unknown is mm.
    #[test]
    fn spatial_units_are_converted_to_mm() {
        let dir = test_dir("units");
        let base = sample_bytes(&dir);
        for (code, per_mm) in [(1u8, 1e-3), (3, 1e3), (0, 1.0), (2 | 8, 1.0)] {
            let mut b = base.clone();
            b[123] = code;
            let scale = |b: &mut Vec<u8>, o: usize| {
                let v = f32::from_le_bytes(b[o..o + 4].try_into().unwrap());
                b[o..o + 4].copy_from_slice(&((f64::from(v) * per_mm) as f32).to_le_bytes());
            };
            for a in 0..3 {
                scale(&mut b, 80 + 4 * a);
            }
            for o in (280..328).step_by(4) {
                scale(&mut b, o);
            }
            for o in [268, 272, 276] {
                scale(&mut b, o);
            }
            let v = read_bytes(&dir, "u.nii", &b).unwrap();
            let want = sample();
            for a in 0..3 {
                assert!(
                    (v.grid.spacing[a] - want.grid.spacing[a]).abs() < 1e-6,
                    "{code}: {:?}",
                    v.grid.spacing
                );
            }
            let (w, x) = (
                v.grid.to_world([1.0, 2.0, 1.0]),
                want.grid.to_world([1.0, 2.0, 1.0]),
            );
            assert!(
                (0..3).all(|i| (w[i] - x[i]).abs() < 1e-5),
                "{code}: {w:?} {x:?}"
            );
            assert_eq!(v.labels, want.labels);
        }
        // Metres read as millimetres would be 1000x too small: had the conversion been
        // missing, the spacing bound would refuse it.
        let mut b = base.clone();
        b[123] = 5;
        let e = read_bytes(&dir, "u.nii", &b).unwrap_err().to_string();
        assert!(e.contains("spatial code 5"), "{e}");
    }

    /// A qform quaternion whose (b, c, d) is longer than a unit vector is normalised, as in
    /// nifti1_io, so the axes keep pixdim's lengths.
    #[test]
    fn long_quaternions_are_normalised() {
        let dir = test_dir("quat");
        let mut b = sample_bytes(&dir);
        b[254..256].copy_from_slice(&0i16.to_le_bytes()); // no sform
        b[252..254].copy_from_slice(&1i16.to_le_bytes());
        for o in [256, 260, 264] {
            b[o..o + 4].copy_from_slice(&0.6f32.to_le_bytes());
        }
        let v = read_bytes(&dir, "q.nii", &b).unwrap();
        let lin = v.grid.affine.fixed_view::<3, 3>(0, 0);
        for a in 0..3 {
            assert!(
                (lin.column(a).norm() - v.grid.spacing[a]).abs() < 1e-6,
                "{lin}"
            );
        }
        // (b, c, d) = (1, 1, 1) / sqrt 3, a = 0: a 180-degree turn about the diagonal.
        let w = v.grid.to_world([1.0, 0.0, 0.0]);
        let o = v.grid.to_world([0.0, 0.0, 0.0]);
        let d = [w[0] - o[0], w[1] - o[1], w[2] - o[2]];
        let want = [-1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0];
        assert!((0..3).all(|i| (d[i] - want[i]).abs() < 1e-6), "{d:?}");
    }

    /// An offset past the extension limit is refused before anything is inflated; streams of
    /// several gzip members (bgzip, parallel writers) are read whole.
    #[test]
    fn offsets_are_bounded_and_gzip_members_concatenate() {
        let dir = test_dir("offset");
        let base = sample_bytes(&dir);
        let mut b = base.clone();
        b[108..112].copy_from_slice(&1e18f32.to_le_bytes());
        let e = read_bytes(&dir, "o.nii.gz", &gzip(&b))
            .unwrap_err()
            .to_string();
        assert!(e.contains("extensions"), "{e}");
        let (head, tail) = base.split_at(400);
        let mut z = gzip(head);
        z.extend(gzip(tail));
        assert_eq!(read_bytes(&dir, "m.nii.gz", &z).unwrap(), sample());
    }
}
