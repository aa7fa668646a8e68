//! NRRD label maps (`.nrrd`, `.nhdr` + detached data): text header, raw / gzip / ascii data.
//!
//! World coordinates are RAS: a header in `left-posterior-superior` (3D Slicer's default) or
//! another oriented space is converted by negating the axes that differ, so NIfTI and NRRD
//! files of the same scan give the same affine.

use std::io::Read;
use std::path::Path;

use flate2::read::MultiGzDecoder;
use nalgebra::Matrix4;

use crate::error::{ModelError, Result};
use crate::nifti::{GZIP_SLACK, MAX_SKIP, ValueType, decode_values, float_label, gzip};
use crate::volume::{Grid, LabelVolume};

fn malformed(path: &Path, reason: impl Into<String>) -> ModelError {
    ModelError::Malformed {
        format: "NRRD",
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn unsupported(path: &Path, reason: impl Into<String>) -> ModelError {
    ModelError::Unsupported {
        format: "NRRD",
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn value_type(s: &str) -> Option<ValueType> {
    Some(match s {
        "signed char" | "int8" | "int8_t" => ValueType::I8,
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => ValueType::U8,
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
            ValueType::I16
        }
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => {
            ValueType::U16
        }
        "int" | "signed int" | "int32" | "int32_t" => ValueType::I32,
        "uint" | "unsigned int" | "uint32" | "uint32_t" => ValueType::U32,
        "longlong"
        | "long long"
        | "long long int"
        | "signed long long"
        | "signed long long int"
        | "int64"
        | "int64_t" => ValueType::I64,
        "ulonglong" | "unsigned long long" | "unsigned long long int" | "uint64" | "uint64_t" => {
            ValueType::U64
        }
        "float" => ValueType::F32,
        "double" => ValueType::F64,
        _ => return None,
    })
}

fn parse_vector(path: &Path, s: &str) -> Result<[f64; 3]> {
    let t = s.trim();
    let inner = t
        .strip_prefix('(')
        .and_then(|x| x.strip_suffix(')'))
        .ok_or_else(|| malformed(path, format!("'{t}' is not a vector like (x,y,z)")))?;
    let parts: Vec<f64> = inner
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| malformed(path, format!("'{t}' has a non-numeric component")))?;
    if parts.len() != 3 || parts.iter().any(|v| !v.is_finite()) {
        return Err(malformed(path, format!("'{t}' is not a finite 3-vector")));
    }
    Ok([parts[0], parts[1], parts[2]])
}

/// Millimetres per unit of a `space units` field (one quoted unit per world axis, all the
/// same); an empty unit is taken as mm.
fn space_units_to_mm(path: &Path, units: &str) -> Result<f64> {
    let names: Vec<&str> = units
        .split('"')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .collect();
    let mut to_mm = None;
    for name in &names {
        let f = match name.to_ascii_lowercase().as_str() {
            "mm" | "millimeter" | "millimeters" | "millimetre" | "millimetres" => 1.0,
            "m" | "meter" | "meters" | "metre" | "metres" => 1000.0,
            "cm" => 10.0,
            "um" | "\u{b5}m" | "micron" | "microns" => 1e-3,
            _ => return Err(unsupported(path, format!("space unit '{name}'"))),
        };
        if to_mm.is_some_and(|t| t != f) {
            return Err(unsupported(path, format!("mixed space units '{units}'")));
        }
        to_mm = Some(f);
    }
    Ok(to_mm.unwrap_or(1.0))
}

/// Signs that take a space's axes to RAS.
fn space_to_ras(path: &Path, space: &str) -> Result<[f64; 3]> {
    Ok(match space.trim().to_ascii_lowercase().as_str() {
        "right-anterior-superior" | "ras" | "scanner-xyz" | "3d-right-handed" => [1.0, 1.0, 1.0],
        "left-posterior-superior" | "lps" => [-1.0, -1.0, 1.0],
        "left-anterior-superior" | "las" => [-1.0, 1.0, 1.0],
        other => return Err(unsupported(path, format!("space '{other}'"))),
    })
}

/// Reads a NRRD label map.
pub fn read(path: &Path) -> Result<LabelVolume> {
    let bytes = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
    if !bytes.starts_with(b"NRRD000") {
        return Err(malformed(path, "missing 'NRRD000x' magic line"));
    }
    // Header: lines up to the first empty line (or the end of a detached header).
    let mut pos = 0usize;
    let mut fields: Vec<(String, String)> = Vec::new();
    let mut first = true;
    loop {
        let end = match bytes[pos..].iter().position(|&b| b == b'\n') {
            Some(e) => pos + e,
            None => bytes.len(),
        };
        let line = std::str::from_utf8(&bytes[pos..end])
            .map_err(|_| malformed(path, "header is not text"))?
            .trim_end_matches('\r');
        pos = (end + 1).min(bytes.len());
        if first {
            first = false;
        } else if line.is_empty() {
            break;
        } else if !line.starts_with('#') && !line.contains(":=") {
            let (k, v) = line
                .split_once(':')
                .ok_or_else(|| malformed(path, format!("header line '{line}' has no ':'")))?;
            fields.push((k.trim().to_ascii_lowercase(), v.trim().to_string()));
        }
        if end >= bytes.len() {
            break;
        }
    }
    let get = |k: &str| fields.iter().find(|(a, _)| a == k).map(|(_, v)| v.as_str());
    let kind_s = get("type").ok_or_else(|| malformed(path, "no 'type' field"))?;
    let kind = value_type(kind_s).ok_or_else(|| unsupported(path, format!("type '{kind_s}'")))?;
    let dimension: usize = get("dimension")
        .ok_or_else(|| malformed(path, "no 'dimension' field"))?
        .parse()
        .map_err(|_| malformed(path, "'dimension' is not an integer"))?;
    let sizes: Vec<usize> = get("sizes")
        .ok_or_else(|| malformed(path, "no 'sizes' field"))?
        .split_whitespace()
        .map(str::parse)
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| malformed(path, "'sizes' are not integers"))?;
    if sizes.len() != dimension {
        return Err(malformed(path, "'sizes' does not match 'dimension'"));
    }
    if dimension != 3 {
        return Err(malformed(
            path,
            format!("dimension {dimension}: a label map must be 3D (export a single labelmap)"),
        ));
    }
    if sizes.contains(&0) {
        return Err(malformed(path, "a size is zero"));
    }
    let dims = [sizes[0], sizes[1], sizes[2]];
    let encoding = get("encoding")
        .ok_or_else(|| malformed(path, "no 'encoding' field"))?
        .to_ascii_lowercase();
    let big = match get("endian") {
        Some("big") => true,
        Some("little") | None => false,
        Some(e) => return Err(malformed(path, format!("endian '{e}'"))),
    };
    let signs = match get("space") {
        Some(s) => space_to_ras(path, s)?,
        None => [1.0; 3],
    };
    let mut affine = Matrix4::identity();
    let mut spacing = [1.0; 3];
    if let Some(dirs) = get("space directions") {
        let vecs: Vec<&str> = dirs
            .split(')')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .collect();
        if vecs.len() != 3 {
            return Err(malformed(path, "'space directions' needs three vectors"));
        }
        for (a, v) in vecs.iter().enumerate() {
            let d = parse_vector(path, &format!("{v})"))?;
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            spacing[a] = n;
            for r in 0..3 {
                affine[(r, a)] = signs[r] * d[r];
            }
        }
    } else if let Some(sp) = get("spacings") {
        let v: Vec<f64> = sp
            .split_whitespace()
            .map(str::parse)
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| malformed(path, "'spacings' are not numbers"))?;
        if v.len() != 3 {
            return Err(malformed(path, "'spacings' needs three values"));
        }
        for a in 0..3 {
            spacing[a] = v[a].abs();
            affine[(a, a)] = v[a];
        }
    }
    if let Some(o) = get("space origin") {
        let o = parse_vector(path, o)?;
        for r in 0..3 {
            affine[(r, 3)] = signs[r] * o[r];
        }
    }
    if let Some(units) = get("space units") {
        let to_mm = space_units_to_mm(path, units)?;
        for r in 0..3 {
            for c in 0..4 {
                affine[(r, c)] *= to_mm;
            }
        }
        spacing = spacing.map(|s| s * to_mm);
    }
    let grid = Grid {
        dims,
        spacing,
        affine,
    };
    grid.validate().map_err(|e| malformed(path, e))?;
    // The data: attached after the blank line, or a detached file.
    let raw: std::borrow::Cow<'_, [u8]> = match get("data file").or_else(|| get("datafile")) {
        Some(f) if f.starts_with("LIST") || f.contains('%') => {
            return Err(unsupported(path, "multi-file data ('LIST' or a pattern)"));
        }
        Some(f) => {
            let p = path.parent().unwrap_or(Path::new(".")).join(f);
            read_data_file(&p, grid.len())?.into()
        }
        None => bytes[pos..].into(),
    };
    let skip: i64 = get("byte skip")
        .or_else(|| get("byteskip"))
        .map(str::parse)
        .transpose()
        .map_err(|_| malformed(path, "'byte skip' is not an integer"))?
        .unwrap_or(0);
    // Skipped bytes are inflated and held with the voxels: bounded, so that a small gzip
    // file cannot claim a skip that inflates gigabytes before the voxels are found short.
    if skip < -1 || skip > MAX_SKIP as i64 {
        return Err(malformed(
            path,
            format!("'byte skip: {skip}' is not -1 or a count of at most {MAX_SKIP} bytes"),
        ));
    }
    // `line skip` lines of the data file come before the data (before decompression, as
    // in teem; `byte skip` applies after it).
    let line_skip: usize = get("line skip")
        .or_else(|| get("lineskip"))
        .map(str::parse)
        .transpose()
        .map_err(|_| malformed(path, "'line skip' is not a non-negative integer"))?
        .unwrap_or(0);
    let mut start = 0usize;
    for _ in 0..line_skip {
        match raw[start..].iter().position(|&b| b == b'\n') {
            Some(e) => start += e + 1,
            None => {
                return Err(malformed(
                    path,
                    format!("'line skip: {line_skip}' skips past the end of the data"),
                ));
            }
        }
    }
    let raw = &raw[start..];
    let need = grid.len() * kind.size();
    let decoded: std::borrow::Cow<'_, [u8]> = match encoding.as_str() {
        "raw" => raw.into(),
        "gzip" | "gz" => {
            // Inflated at most `GZIP_SLACK` bytes past the voxels (with `byte skip: -1` the
            // voxels are the stream's last bytes, so the slack bounds what precedes them):
            // see `GZIP_SLACK`.
            let used = need.saturating_add(skip.max(0) as usize);
            let mut out = Vec::new();
            MultiGzDecoder::new(raw)
                .take(used.saturating_add(GZIP_SLACK + 1) as u64)
                .read_to_end(&mut out)
                .map_err(|e| malformed(path, format!("corrupt or truncated gzip data: {e}")))?;
            if out.len() > used.saturating_add(GZIP_SLACK) {
                return Err(malformed(
                    path,
                    format!("the gzip data run more than {GZIP_SLACK} bytes past the voxels"),
                ));
            }
            out.into()
        }
        "ascii" | "text" | "txt" => {
            let text = String::from_utf8_lossy(raw);
            // Only the voxels' values are parsed (what follows is ignored, as past raw data),
            // each within the declared type.
            let labels: Vec<i64> = text
                .split_whitespace()
                .take(grid.len())
                .map(|t| {
                    t.parse::<f64>()
                        .map_err(|_| format!("'{}' is not a number", shorten(t)))
                        .and_then(float_label)
                        .and_then(|v| {
                            if kind.holds(v) {
                                Ok(v)
                            } else {
                                Err(format!("{v} does not fit the type '{kind_s}'"))
                            }
                        })
                        .map_err(|e| malformed(path, format!("ascii value: {e}")))
                })
                .collect::<Result<_>>()?;
            if labels.len() < grid.len() {
                return Err(malformed(
                    path,
                    format!(
                        "truncated: {} ascii values, {} voxels",
                        labels.len(),
                        grid.len()
                    ),
                ));
            }
            return Ok(LabelVolume { grid, labels });
        }
        other => return Err(unsupported(path, format!("encoding '{other}'"))),
    };
    let data = if skip == -1 {
        if decoded.len() < need {
            return Err(malformed(path, "truncated voxel data"));
        }
        &decoded[decoded.len() - need..]
    } else if skip >= 0 && (skip as usize) <= decoded.len() {
        &decoded[skip as usize..]
    } else {
        return Err(malformed(path, "invalid 'byte skip'"));
    };
    let labels = decode_values(data, grid.len(), kind, big).map_err(|e| malformed(path, e))?;
    Ok(LabelVolume { grid, labels })
}

/// Reads a detached data file of a volume of `voxels` voxels: a regular file only (a
/// `data file: /dev/zero` or a FIFO would never end), and at most as many bytes as any
/// encoding of that many voxels can take (ascii values of up to 24 characters each, plus the
/// skips), so that a file that is still growing cannot exhaust memory.
fn read_data_file(p: &Path, voxels: usize) -> Result<Vec<u8>> {
    let meta = std::fs::metadata(p).map_err(|e| ModelError::io(p, e))?;
    if !meta.is_file() {
        return Err(malformed(p, "the data file is not a regular file"));
    }
    let cap = voxels
        .saturating_mul(24)
        .saturating_add(MAX_SKIP + GZIP_SLACK + (1 << 20));
    let mut out = Vec::new();
    std::fs::File::open(p)
        .and_then(|f| f.take(cap as u64 + 1).read_to_end(&mut out))
        .map_err(|e| ModelError::io(p, e))?;
    if out.len() > cap {
        return Err(malformed(
            p,
            format!("the data file is larger than {cap} bytes, more than {voxels} voxels need"),
        ));
    }
    Ok(out)
}

/// A value from a file as quoted in an error: at most 32 characters.
fn shorten(t: &str) -> String {
    match t.char_indices().nth(32) {
        Some((i, _)) => format!("{}...", &t[..i]),
        None => t.to_string(),
    }
}

/// Writes a NRRD label map (uint8 or int32, gzip, RAS space).
pub fn write(path: &Path, vol: &LabelVolume) -> Result<()> {
    let g = &vol.grid;
    let small = vol.labels.iter().all(|&v| (0..=255).contains(&v));
    let fits = vol.labels.iter().all(|&v| i32::try_from(v).is_ok());
    if !fits {
        return Err(ModelError::Write {
            path: path.to_path_buf(),
            reason: "labels do not fit in 32 bits".into(),
        });
    }
    let col = |a: usize| {
        format!(
            "({},{},{})",
            g.affine[(0, a)],
            g.affine[(1, a)],
            g.affine[(2, a)]
        )
    };
    let header = format!(
        "NRRD0004\n# written by dexopt\ntype: {}\ndimension: 3\nspace: right-anterior-superior\nsizes: {} {} {}\nspace directions: {} {} {}\nkinds: domain domain domain\nendian: little\nencoding: gzip\nspace origin: ({},{},{})\n\n",
        if small { "uint8" } else { "int32" },
        g.dims[0],
        g.dims[1],
        g.dims[2],
        col(0),
        col(1),
        col(2),
        g.affine[(0, 3)],
        g.affine[(1, 3)],
        g.affine[(2, 3)],
    );
    let mut data = Vec::new();
    for &v in &vol.labels {
        if small {
            data.push(v as u8);
        } else {
            data.extend_from_slice(&(v as i32).to_le_bytes());
        }
    }
    let mut out = header.into_bytes();
    out.extend_from_slice(&gzip(&data));
    std::fs::write(path, out).map_err(|e| ModelError::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir() -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("dexopt-nrrd-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn sample() -> LabelVolume {
        let mut affine = Matrix4::identity();
        affine[(0, 0)] = 0.8;
        affine[(1, 1)] = 0.8;
        affine[(2, 2)] = 1.25;
        affine[(0, 3)] = 12.5;
        affine[(1, 3)] = -3.0;
        LabelVolume {
            grid: Grid {
                dims: [4, 3, 2],
                spacing: [0.8, 0.8, 1.25],
                affine,
            },
            labels: (0..24).map(|i| (i % 3) as i64).collect(),
        }
    }

    #[test]
    fn round_trip() {
        let p = dir().join("a.nrrd");
        write(&p, &sample()).unwrap();
        assert_eq!(read(&p).unwrap(), sample());
    }

    #[test]
    fn slicer_style_lps_raw_header() {
        let p = dir().join("lps.nrrd");
        let mut f = b"NRRD0004\n# Complete NRRD file format specification at:\ntype: short\ndimension: 3\nspace: left-posterior-superior\nsizes: 2 2 1\nspace directions: (0.5,0,0) (0,0.5,0) (0,0,2)\nkinds: domain domain domain\nendian: big\nencoding: raw\nspace origin: (10,20,30)\nSegment0_ID:=Segment_1\n\n".to_vec();
        for v in [0i16, 1, 2, 300] {
            f.extend_from_slice(&v.to_be_bytes());
        }
        std::fs::write(&p, &f).unwrap();
        let v = read(&p).unwrap();
        assert_eq!(v.labels, vec![0, 1, 2, 300]);
        assert_eq!(v.grid.spacing, [0.5, 0.5, 2.0]);
        let w = v.grid.to_world([1.0, 1.0, 0.0]);
        assert_eq!(w, [-10.5, -20.5, 30.0]);
    }

    /// `line skip` lines of a data file come before `byte skip` and the data.
    #[test]
    fn line_skip_then_byte_skip() {
        let d = dir();
        let mut data = b"a first line\nand a second\n".to_vec();
        data.extend_from_slice(&[9, 9, 0, 1, 2, 3]);
        std::fs::write(d.join("ls.raw"), &data).unwrap();
        std::fs::write(
            d.join("ls.nhdr"),
            "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 1\nspacings: 1 1 1\nencoding: raw\nline skip: 2\nbyte skip: 2\ndata file: ls.raw\n",
        )
        .unwrap();
        assert_eq!(read(&d.join("ls.nhdr")).unwrap().labels, vec![0, 1, 2, 3]);
        // gzip: the lines are skipped in the file, the bytes in the inflated stream.
        let mut gz = b"text\n".to_vec();
        gz.extend_from_slice(&gzip(&[9, 0, 1, 2, 3]));
        std::fs::write(d.join("lz.raw.gz"), &gz).unwrap();
        std::fs::write(
            d.join("lz.nhdr"),
            "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 1\nspacings: 1 1 1\nencoding: gzip\nlineskip: 1\nbyteskip: 1\ndata file: lz.raw.gz\n",
        )
        .unwrap();
        assert_eq!(read(&d.join("lz.nhdr")).unwrap().labels, vec![0, 1, 2, 3]);
    }

    /// A gzip stream that inflates far past the voxels is refused after `GZIP_SLACK` bytes
    /// more, instead of being inflated whole.
    #[test]
    fn gzip_bombs_are_refused() {
        let p = dir().join("bomb.nrrd");
        let mut f =
            b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: gzip\n\n".to_vec();
        f.extend_from_slice(&gzip(&vec![0u8; 64 << 20]));
        assert!(f.len() < 200_000);
        std::fs::write(&p, &f).unwrap();
        let e = read(&p).unwrap_err().to_string();
        assert!(e.contains("past the voxels"), "{e}");
    }

    #[test]
    fn detached_ascii_and_errors() {
        let d = dir();
        std::fs::write(d.join("x.raw"), "0 1 2 3 4 5 6 7").unwrap();
        std::fs::write(
            d.join("x.nhdr"),
            "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nspacings: 1 1 1\nencoding: ascii\ndata file: x.raw\n",
        )
        .unwrap();
        assert_eq!(
            read(&d.join("x.nhdr")).unwrap().labels,
            (0..8).collect::<Vec<_>>()
        );
        // Values past the voxels are not read (as past raw data).
        std::fs::write(d.join("x.raw"), "0 1 2 3 4 5 6 7 8 junk").unwrap();
        assert_eq!(read(&d.join("x.nhdr")).unwrap().labels.len(), 8);
        let bad = [
            (
                "NRRD0004\ntype: uchar\ndimension: 4\nsizes: 1 2 2 2\nencoding: raw\n\n",
                "3D",
            ),
            (
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n\n\x01",
                "truncated",
            ),
            (
                "NRRD0004\ntype: quux\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n\n",
                "type",
            ),
            (
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2\nencoding: raw\n\n",
                "sizes",
            ),
            (
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: gzip\n\nxx",
                "gzip",
            ),
            (
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: bzip2\n\nx",
                "encoding",
            ),
            ("hello", "magic"),
        ];
        let bad = [
            bad.as_slice(),
            &[
                // Sizes whose product overflows (wraps to 0, and to 2 voxels).
                (
                    "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4294967296 4294967296 1\nencoding: raw\n\n\x01",
                    "too large",
                ),
                (
                    "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 9223372036854775809 2 1\nencoding: raw\n\n\x01\x02",
                    "too large",
                ),
                // Ascii labels too large to be exact integers (they would merge).
                (
                    "NRRD0004\ntype: double\ndimension: 3\nsizes: 2 1 1\nencoding: ascii\n\n2e19 3e19",
                    "not an integer",
                ),
                (
                    "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: raw\nline skip: 2\n\nx\n",
                    "line skip",
                ),
                (
                    "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: raw\nline skip: -1\n\nx\n",
                    "line skip",
                ),
                // Ascii values must fit the declared type.
                (
                    "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 1 1\nencoding: ascii\n\n1 300",
                    "300 does not fit the type 'uchar'",
                ),
                (
                    "NRRD0004\ntype: ushort\ndimension: 3\nsizes: 2 1 1\nencoding: ascii\n\n-1 0",
                    "-1 does not fit the type 'ushort'",
                ),
                // A bad token is quoted, shortened.
                (
                    "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: ascii\n\nabcdefghijklmnopqrstuvwxyz0123456789xyz",
                    "'abcdefghijklmnopqrstuvwxyz012345...' is not a number",
                ),
                // Detached data must be a regular file (a directory, `/dev/zero`, a FIFO).
                (
                    "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: raw\ndata file: .\n",
                    "not a regular file",
                ),
                (
                    "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: raw\ndata file: /dev/zero\n",
                    "not a regular file",
                ),
            ],
        ]
        .concat();
        for (i, (text, want)) in bad.iter().enumerate() {
            let p = d.join(format!("bad{i}.nrrd"));
            std::fs::write(&p, text).unwrap();
            let e = read(&p).unwrap_err().to_string();
            assert!(e.contains(want), "case {i}: {e}");
        }
    }

    /// A skip past `MAX_SKIP` is refused before anything is inflated; concatenated gzip
    /// members are read whole.
    #[test]
    fn skips_are_bounded_and_gzip_members_concatenate() {
        let d = dir();
        let p = d.join("skip.nrrd");
        let mut f = b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: gzip\nbyte skip: 9000000000000000000\n\n".to_vec();
        f.extend_from_slice(&gzip(&[0u8; 16]));
        std::fs::write(&p, &f).unwrap();
        let e = read(&p).unwrap_err().to_string();
        assert!(e.contains("byte skip"), "{e}");
        let mut f =
            b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 1\nencoding: gzip\n\n".to_vec();
        f.extend_from_slice(&gzip(&[0, 1]));
        f.extend_from_slice(&gzip(&[2, 3]));
        std::fs::write(&p, &f).unwrap();
        assert_eq!(read(&p).unwrap().labels, vec![0, 1, 2, 3]);
    }

    /// `space units` scale the directions and the origin to mm; unknown units are refused,
    /// and a sheared `space directions` is refused by the grid's validation.
    #[test]
    fn space_units_and_sheared_directions() {
        let d = dir();
        let p = d.join("units.nrrd");
        let head = |extra: &str| {
            let mut f = format!("NRRD0004\ntype: uchar\ndimension: 3\nspace: RAS\nsizes: 2 2 1\n{extra}encoding: raw\n\n").into_bytes();
            f.extend_from_slice(&[0, 1, 2, 3]);
            f
        };
        std::fs::write(&p, head("space directions: (0.0005,0,0) (0,0.0005,0) (0,0,0.002)\nspace origin: (0.01,0,0)\nspace units: \"m\" \"m\" \"m\"\n")).unwrap();
        let v = read(&p).unwrap();
        assert!(
            (0..3).all(|a| (v.grid.spacing[a] - [0.5, 0.5, 2.0][a]).abs() < 1e-12),
            "{:?}",
            v.grid.spacing
        );
        assert!((v.grid.to_world([0.0; 3])[0] - 10.0).abs() < 1e-12);
        for (extra, want) in [
            (
                "space directions: (1,0,0) (0,1,0) (0,0,1)\nspace units: \"furlong\" \"mm\" \"mm\"\n",
                "furlong",
            ),
            (
                "space directions: (1,0,0) (0,1,0) (0,0,1)\nspace units: \"m\" \"mm\" \"mm\"\n",
                "mixed",
            ),
            (
                "space directions: (1,0,0) (0.5,1,0) (0,0,1)\n",
                "not orthogonal",
            ),
        ] {
            std::fs::write(&p, head(extra)).unwrap();
            let e = read(&p).unwrap_err().to_string();
            assert!(e.contains(want), "{extra}: {e}");
        }
    }
}
