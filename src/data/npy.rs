//! A reader for NumPy `.npy` files, enough for the authors' coords files: a 1-D or 2-D
//! array of little-endian floats or integers in C order. Anything else is a clear error.

use super::DataError;

/// A 2-D array of f64 (a 1-D array is read as one row).
#[derive(Debug, Clone, PartialEq)]
pub struct Array2 {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f64>,
}

impl Array2 {
    pub fn row(&self, i: usize) -> &[f64] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }
}

const MAGIC: &[u8] = b"\x93NUMPY";

pub fn parse(bytes: &[u8]) -> Result<Array2, DataError> {
    let bad = |m: &str| DataError::Invalid(format!("not a readable .npy file: {m}"));
    if bytes.len() < 10 || !bytes.starts_with(MAGIC) {
        return Err(bad("missing the NUMPY magic"));
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(bad("truncated header"));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(bad(&format!("unknown version {v}"))),
    };
    let end = start
        .checked_add(header_len)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| bad("truncated header"))?;
    let header = std::str::from_utf8(&bytes[start..end]).map_err(|_| bad("header is not text"))?;
    let descr = dict_value(header, "descr").ok_or_else(|| bad("no descr"))?;
    let fortran = dict_value(header, "fortran_order").ok_or_else(|| bad("no fortran_order"))?;
    let shape = dict_value(header, "shape").ok_or_else(|| bad("no shape"))?;
    if fortran.trim() != "False" {
        return Err(bad("Fortran-ordered arrays are not supported"));
    }
    let descr = descr.trim().trim_matches(|c| c == '\'' || c == '"');
    let (size, read): (usize, fn(&[u8]) -> f64) = match descr {
        "<f8" => (8, |b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8]))),
        "<f4" => (4, |b| {
            f32::from_le_bytes(b.try_into().unwrap_or([0; 4])) as f64
        }),
        "<i8" => (8, |b| {
            i64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f64
        }),
        "<i4" => (4, |b| {
            i32::from_le_bytes(b.try_into().unwrap_or([0; 4])) as f64
        }),
        "|u1" => (1, |b| b[0] as f64),
        d => return Err(bad(&format!("unsupported dtype {d}"))),
    };
    let dims: Vec<usize> = shape
        .trim()
        .trim_start_matches('(')
        .trim_end_matches(')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| bad("bad shape")))
        .collect::<Result<_, _>>()?;
    let (rows, cols) = match dims.as_slice() {
        [] => (1, 1),
        [n] => (1, *n),
        [r, c] => (*r, *c),
        _ => return Err(bad("more than 2 dimensions")),
    };
    let count = rows
        .checked_mul(cols)
        .ok_or_else(|| bad("shape overflows"))?;
    let need = count
        .checked_mul(size)
        .ok_or_else(|| bad("shape overflows"))?;
    let body = &bytes[end..];
    if body.len() < need {
        return Err(bad("the data is shorter than its shape says"));
    }
    let data = body[..need].chunks_exact(size).map(read).collect();
    Ok(Array2 { rows, cols, data })
}

/// The value text of `'key': value` in the header's Python dict literal.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pat1 = format!("'{key}':");
    let pat2 = format!("\"{key}\":");
    let i = header
        .find(&pat1)
        .map(|i| i + pat1.len())
        .or_else(|| header.find(&pat2).map(|i| i + pat2.len()))?;
    let rest = &header[i..];
    let rest_trim = rest.trim_start();
    if rest_trim.starts_with('(') {
        let close = rest_trim.find(')')?;
        return Some(&rest_trim[..=close]);
    }
    let end = rest.find([',', '}']).unwrap_or(rest.len());
    Some(&rest[..end])
}

/// Encodes a 2-D f64 array (used by tests and by anyone writing the authors' layout).
pub fn write_f64(rows: usize, cols: usize, data: &[f64]) -> Vec<u8> {
    let mut header =
        format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 8);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_a_coords_array() {
        let data = [3.0, 10.5, 20.25, 41.0, 7.0, 100.0, 200.0, 200.0];
        let a = parse(&write_f64(2, 4, &data)).unwrap();
        assert_eq!((a.rows, a.cols), (2, 4));
        assert_eq!(a.row(1), &data[4..]);
    }

    #[test]
    fn broken_files_are_errors_not_panics() {
        let good = write_f64(2, 4, &[0.0; 8]);
        assert!(parse(&good[..good.len() - 1]).is_err());
        assert!(parse(&good[..12]).is_err());
        assert!(parse(b"hello").is_err());
        let mut f4 = good.clone();
        let s = String::from_utf8_lossy(&f4[10..80]).replace("<f8", "<c8");
        f4[10..80].copy_from_slice(s.as_bytes());
        assert!(parse(&f4).is_err());
        let huge = String::from_utf8_lossy(&good).replace("(2, 4)", "(9999999999999, 99999)");
        assert!(parse(huge.as_bytes()).is_err());
    }
}
