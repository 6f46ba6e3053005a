//! A reader for 2-D little-endian float `.npy` arrays (the LLFF `poses_bounds.npy`).

use super::FormatError;
use std::path::Path;

/// A row-major 2-D array of f64.
#[derive(Debug, Clone, PartialEq)]
pub struct Array2 {
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
    /// `rows * cols` values, row-major.
    pub data: Vec<f64>,
}

impl Array2 {
    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f64] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }
}

/// Parses a `.npy` file holding a 2-D `<f8` or `<f4` array in C order.
///
/// # Errors
/// [`FormatError::Invalid`] naming `path` when the bytes are not such an array.
pub fn parse_npy_2d(bytes: &[u8], path: &Path) -> Result<Array2, FormatError> {
    let bad = |why: &str| FormatError::invalid(path, why);
    let magic = b"\x93NUMPY";
    if bytes.len() < 10 || !bytes.starts_with(magic) {
        return Err(bad("not a .npy file (bad magic)"));
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 => {
            let Some(len) = bytes.get(8..12) else {
                return Err(bad("truncated header"));
            };
            (
                u32::from_le_bytes([len[0], len[1], len[2], len[3]]) as usize,
                12,
            )
        }
        v => return Err(bad(&format!("unsupported .npy version {v}"))),
    };
    let Some(header) = bytes.get(start..start + header_len) else {
        return Err(bad("truncated header"));
    };
    let header = std::str::from_utf8(header).map_err(|_| bad("header is not text"))?;
    let field = |key: &str| -> Option<&str> {
        let at = header.find(&format!("'{key}'"))?;
        let rest = header[at + key.len() + 2..]
            .trim_start()
            .strip_prefix(':')?
            .trim_start();
        Some(rest)
    };
    let descr = field("descr").ok_or_else(|| bad("header has no descr"))?;
    let width = if descr.starts_with("'<f8'") {
        8
    } else if descr.starts_with("'<f4'") {
        4
    } else {
        return Err(bad(&format!(
            "dtype {} is not <f8 or <f4",
            descr.split(',').next().unwrap_or("")
        )));
    };
    let fortran = field("fortran_order").ok_or_else(|| bad("header has no fortran_order"))?;
    if fortran.starts_with("True") {
        return Err(bad("Fortran-ordered arrays are not supported"));
    }
    let shape = field("shape").ok_or_else(|| bad("header has no shape"))?;
    let shape = shape
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| bad("bad shape"))?;
    let dims: Vec<usize> = shape
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(str::parse)
        .collect::<Result<_, _>>()
        .map_err(|_| bad("bad shape"))?;
    let [rows, cols] = dims[..] else {
        return Err(bad(&format!("expected a 2-D array, the shape is {dims:?}")));
    };
    let body = &bytes[start + header_len..];
    let needed = rows
        .checked_mul(cols)
        .and_then(|c| c.checked_mul(width))
        .ok_or_else(|| bad("shape overflows"))?;
    if body.len() != needed {
        return Err(bad(&format!(
            "{rows}x{cols} array needs {needed} data bytes, the file has {}",
            body.len()
        )));
    }
    let data: Vec<f64> = if width == 8 {
        body.chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect()
    } else {
        body.chunks_exact(4)
            .map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])))
            .collect()
    };
    if data.iter().any(|v| !v.is_finite()) {
        return Err(bad("the array holds NaN or infinite values"));
    }
    Ok(Array2 { rows, cols, data })
}

/// Encodes a 2-D `<f8` array as `.npy` (version 1.0).
pub fn encode_npy_2d(array: &Array2) -> Vec<u8> {
    let mut header = format!(
        "{{'descr': '<f8', 'fortran_order': False, 'shape': ({}, {}), }}",
        array.rows, array.cols
    );
    // Pad so that the data starts at a multiple of 64 bytes, ending in '\n'.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(
        &u16::try_from(header.len())
            .unwrap_or(u16::MAX)
            .to_le_bytes(),
    );
    out.extend_from_slice(header.as_bytes());
    for v in &array.data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() -> Result<(), Box<dyn std::error::Error>> {
        let a = Array2 {
            rows: 2,
            cols: 3,
            data: vec![1.0, -2.5, 3.0, 4.0, 5.0, 6.125],
        };
        let bytes = encode_npy_2d(&a);
        assert_eq!(parse_npy_2d(&bytes, Path::new("x.npy"))?, a);
        Ok(())
    }

    #[test]
    fn rejects_a_shape_that_overflows() {
        let header =
            "{'descr': '<f8', 'fortran_order': False, 'shape': (4611686018427387904, 4), }";
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        let err = parse_npy_2d(&bytes, Path::new("big.npy")).map(|_| ());
        assert!(matches!(err, Err(FormatError::Invalid { .. })), "{err:?}");
    }

    #[test]
    fn rejects_truncated_data() {
        let a = Array2 {
            rows: 2,
            cols: 2,
            data: vec![1.0; 4],
        };
        let bytes = encode_npy_2d(&a);
        let err = parse_npy_2d(&bytes[..bytes.len() - 3], Path::new("p.npy")).map(|_| ());
        assert!(matches!(err, Err(FormatError::Invalid { .. })), "{err:?}");
    }
}
