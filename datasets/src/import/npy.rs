//! A small, strict reader of NumPy's `.npy` format (versions 1–3): the header's `descr`,
//! `fortran_order` and `shape`, then exactly `prod(shape) × itemsize` bytes.

/// Element types the importers accept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kind {
    /// IEEE float (`f4`, `f8`).
    Float,
    /// Signed integer (`i1` … `i8`).
    Int,
    /// Unsigned integer (`u1` … `u8`).
    Uint,
    /// NumPy bool (`|b1`).
    Bool,
}

/// A decoded `.npy` array.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct NpyArray {
    /// The `descr` string as written (`<f4`).
    pub descr: String,
    /// Element kind.
    pub kind: Kind,
    /// Bytes per element.
    pub itemsize: usize,
    /// Whether the bytes are big-endian.
    pub big_endian: bool,
    /// The shape.
    pub shape: Vec<usize>,
    /// The raw element bytes, C order.
    pub data: Vec<u8>,
}

impl NpyArray {
    /// Elements.
    pub fn len(&self) -> usize {
        self.data.len() / self.itemsize.max(1)
    }

    fn element(&self, i: usize) -> f64 {
        let b = &self.data[i * self.itemsize..(i + 1) * self.itemsize];
        let mut buf = [0u8; 8];
        buf[..b.len()].copy_from_slice(b);
        if self.big_endian {
            buf[..b.len()].reverse();
        }
        match (self.kind, self.itemsize) {
            (Kind::Float, 4) => f32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]]) as f64,
            (Kind::Float, _) => f64::from_le_bytes(buf),
            (Kind::Bool | Kind::Uint, _) => u64::from_le_bytes(buf) as f64,
            (Kind::Int, n) => {
                // Sign-extend from n bytes.
                let shift = 64 - 8 * n as u32;
                ((i64::from_le_bytes(buf) << shift) >> shift) as f64
            }
        }
    }

    /// The values as f32 (float arrays only).
    pub fn floats(&self) -> Option<Vec<f32>> {
        if self.kind != Kind::Float {
            return None;
        }
        if self.itemsize == 4 && !self.big_endian {
            return Some(
                self.data
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            );
        }
        Some((0..self.len()).map(|i| self.element(i) as f32).collect())
    }

    /// The values as f64, for 0/1 checks.
    pub fn as_f64(&self) -> Vec<f64> {
        (0..self.len()).map(|i| self.element(i)).collect()
    }
}

/// Parses `bytes` as one `.npy` file; the error says what is wrong.
pub(crate) fn parse_npy(bytes: &[u8]) -> Result<NpyArray, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy array (no \\x93NUMPY magic)".into());
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 => {
            let b = bytes.get(8..12).ok_or("truncated .npy header")?;
            (u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize, 12)
        }
        v => return Err(format!(".npy format version {v} is not supported")),
    };
    let header = bytes
        .get(start..start.saturating_add(header_len))
        .ok_or("truncated .npy header")?;
    let header = std::str::from_utf8(header).map_err(|_| "the .npy header is not text")?;
    let descr = dict_value(header, "descr")
        .and_then(|v| v.strip_prefix('\'').and_then(|v| v.split('\'').next()))
        .ok_or("the .npy header has no 'descr'")?
        .to_string();
    let fortran =
        dict_value(header, "fortran_order").ok_or("the .npy header has no 'fortran_order'")?;
    if fortran.starts_with("True") {
        return Err(
            "Fortran-ordered arrays are not supported; save with np.ascontiguousarray".into(),
        );
    }
    let shape_text = dict_value(header, "shape")
        .and_then(|v| v.strip_prefix('('))
        .and_then(|v| v.split(')').next())
        .ok_or("the .npy header has no 'shape'")?;
    let shape = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("shape entry {s:?} is not a size"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let (big_endian, code) = match descr.as_bytes().first() {
        Some(b'<') | Some(b'|') | Some(b'=') => (false, &descr[1..]),
        Some(b'>') => (true, &descr[1..]),
        _ => return Err(format!("dtype {descr:?} is not supported")),
    };
    let (kind, itemsize) = match code {
        "f4" => (Kind::Float, 4),
        "f8" => (Kind::Float, 8),
        "b1" => (Kind::Bool, 1),
        "u1" => (Kind::Uint, 1),
        "u2" => (Kind::Uint, 2),
        "u4" => (Kind::Uint, 4),
        "u8" => (Kind::Uint, 8),
        "i1" => (Kind::Int, 1),
        "i2" => (Kind::Int, 2),
        "i4" => (Kind::Int, 4),
        "i8" => (Kind::Int, 8),
        _ => {
            return Err(format!(
                "dtype {descr:?} is not supported (expected a float, int or bool array)"
            ));
        }
    };
    let elems = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| format!("shape {shape:?} overflows"))?;
    let data = &bytes[start + header_len..];
    let need = elems.checked_mul(itemsize).ok_or("shape overflows")?;
    if data.len() != need {
        return Err(format!(
            "shape {shape:?} of {descr} needs {need} bytes of data, the array holds {} (truncated?)",
            data.len()
        ));
    }
    Ok(NpyArray {
        descr,
        kind,
        itemsize,
        big_endian,
        shape,
        data: data.to_vec(),
    })
}

/// The text after `'key':` in a Python dict literal, trimmed.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pat = format!("'{key}':");
    let at = header.find(&pat)?;
    Some(header[at + pat.len()..].trim_start())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(descr: &str, shape: &str, data: &[u8]) -> Vec<u8> {
        let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
        while (10 + h.len() + 1) % 64 != 0 {
            h.push(' ');
        }
        h.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend_from_slice(&(h.len() as u16).to_le_bytes());
        out.extend_from_slice(h.as_bytes());
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn floats_ints_and_bools_decode() {
        let a = parse_npy(&npy("<f4", "(2, 1)", &[0, 0, 128, 63, 0, 0, 0, 64])).unwrap();
        assert_eq!(a.shape, vec![2, 1]);
        assert_eq!(a.floats().unwrap(), vec![1.0, 2.0]);
        let b = parse_npy(&npy("|b1", "(3,)", &[1, 0, 1])).unwrap();
        assert_eq!(b.as_f64(), vec![1.0, 0.0, 1.0]);
        let i = parse_npy(&npy("<i2", "(1,)", &(-3i16).to_le_bytes())).unwrap();
        assert_eq!(i.as_f64(), vec![-3.0]);
        assert!(i.floats().is_none());
        let be = parse_npy(&npy(">f8", "(1,)", &2.5f64.to_be_bytes())).unwrap();
        assert_eq!(be.floats().unwrap(), vec![2.5]);
    }

    #[test]
    fn truncated_hostile_and_unsupported_arrays_are_errors() {
        let e = parse_npy(&npy("<f4", "(2,)", &[0, 0, 128])).unwrap_err();
        assert!(e.contains("needs 8 bytes"), "{e}");
        let e = parse_npy(&npy("<f4", "(18446744073709551615, 4)", &[])).unwrap_err();
        assert!(e.contains("overflows"), "{e}");
        assert!(parse_npy(&npy("<U3", "(1,)", &[0; 12])).is_err());
        assert!(parse_npy(b"\x93NUMPY\x01\x00\xff\xff{").is_err());
        assert!(parse_npy(b"PK\x03\x04").is_err());
    }
}
