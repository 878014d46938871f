//! Reading untrusted HDF5 files with `hdf5-pure`: every declared shape is checked against
//! the file's size before anything is allocated for it, every dtype against what the key
//! needs, and a panic inside the decoder becomes an error naming the file.

use std::cell::Cell;
use std::collections::HashMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use hdf5_pure::{AttrValue, DType, Error as H5Error, FormatError};

use crate::import::flat::Matrix;
use crate::{DatasetError, MAX_EXPANSION, MEMORY_FLOOR, Result};

/// Deepest group nesting [`H5::all_datasets`] follows (D4RL files nest 2 deep:
/// `infos/qpos`, `metadata/...`).
const MAX_DEPTH: usize = 32;

/// Most groups [`H5::all_datasets`] visits (D4RL files hold a handful).
const MAX_GROUPS: usize = 10_000;

/// An open HDF5 file and the decoded bytes it may still claim.
pub(crate) struct H5 {
    file: hdf5_pure::File,
    path: PathBuf,
    /// Decoded bytes the file may claim in all: [`MEMORY_FLOOR`] + size × [`MAX_EXPANSION`]
    /// (deflate rarely beats 20× on float data; a claim past this is a hostile shape).
    budget: u64,
    claimed: Cell<u64>,
    /// Handles of the root's child groups, so that `episode_N/key` is looked up in its
    /// group rather than resolved from the root each time (Minari files have thousands).
    children: std::cell::RefCell<Option<HashMap<String, hdf5_pure::Group>>>,
}

/// Runs `f`, turning a panic inside the HDF5 decoder into an error for `path` / `key`.
fn guard<T>(path: &Path, key: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(panic) => {
            let what = crate::error::panic_message(panic.as_ref());
            Err(DatasetError::source(
                path,
                key,
                format!("not readable as HDF5 (truncated or corrupt): {what}"),
            ))
        }
    }
}

fn is_missing(e: &H5Error) -> bool {
    matches!(e, H5Error::Format(FormatError::PathNotFound(_)))
}

impl H5 {
    /// Opens `path`; a file that is not HDF5, or is cut short, is an error naming it.
    pub fn open(path: &Path) -> Result<H5> {
        let size = std::fs::metadata(path)
            .map_err(|e| DatasetError::io(path, e))?
            .len();
        let file = guard(path, "", || {
            hdf5_pure::File::open(path).map_err(|e| match e {
                H5Error::Io(e) => DatasetError::io(path, e),
                e => DatasetError::source(
                    path,
                    "",
                    format!("not a readable HDF5 file (truncated or corrupt): {e}"),
                ),
            })
        })?;
        Ok(H5 {
            file,
            path: path.to_path_buf(),
            budget: MEMORY_FLOOR.saturating_add(size.saturating_mul(MAX_EXPANSION)),
            claimed: Cell::new(0),
            children: Default::default(),
        })
    }

    /// The group `name`: a child of the root from the cache, else resolved by path.
    fn group(&self, name: &str) -> Result<hdf5_pure::Group> {
        let mut cache = self.children.borrow_mut();
        if cache.is_none() {
            let root = self.file.root();
            let children = root
                .iter_groups()
                .map_err(|e| self.h5_err("", e))?
                .collect::<HashMap<_, _>>();
            *cache = Some(children);
        }
        if let Some(g) = cache.as_ref().and_then(|c| c.get(name)) {
            return Ok(g.clone());
        }
        self.file.group(name).map_err(|e| self.h5_err(name, e))
    }

    fn err(&self, key: &str, message: impl Into<String>) -> DatasetError {
        DatasetError::source(&self.path, key, message)
    }

    fn h5_err(&self, key: &str, e: H5Error) -> DatasetError {
        self.err(
            key,
            format!("not readable (truncated or corrupt file?): {e}"),
        )
    }

    /// The names of the datasets and groups directly under `group` ("" for the root), sorted.
    pub fn members(&self, group: &str) -> Result<(Vec<String>, Vec<String>)> {
        guard(&self.path, group, || {
            let g = if group.is_empty() {
                self.file.root()
            } else {
                self.group(group)?
            };
            let mut datasets = g.datasets().map_err(|e| self.h5_err(group, e))?;
            let mut groups = g.groups().map_err(|e| self.h5_err(group, e))?;
            datasets.sort();
            groups.sort();
            Ok((datasets, groups))
        })
    }

    /// Every dataset path under `group`, recursively ("" for the whole file), visiting at
    /// most [`MAX_GROUPS`] groups at most [`MAX_DEPTH`] deep: a hard link from a group to
    /// itself or an ancestor (legal HDF5) would otherwise make the walk endless.
    pub fn all_datasets(&self, group: &str) -> Result<Vec<String>> {
        let mut out = Vec::new();
        let mut stack = vec![(group.to_string(), 0usize)];
        let mut visited = 0usize;
        while let Some((g, depth)) = stack.pop() {
            visited += 1;
            if depth > MAX_DEPTH || visited > MAX_GROUPS {
                return Err(self.err(
                    &g,
                    format!(
                        "groups nested more than {MAX_DEPTH} deep or more than {MAX_GROUPS} of \
                         them (a link cycle?); D4RL files hold a few flat arrays"
                    ),
                ));
            }
            let (datasets, groups) = self.members(&g)?;
            let join = |name: &str| {
                if g.is_empty() {
                    name.to_string()
                } else {
                    format!("{g}/{name}")
                }
            };
            out.extend(datasets.iter().map(|d| join(d)));
            stack.extend(groups.iter().map(|s| (join(s), depth + 1)));
            if out.len() + stack.len() > 1_000_000 {
                return Err(self.err(group, "more than a million objects"));
            }
        }
        out.sort();
        Ok(out)
    }

    /// The string-valued (or number-valued, printed) attributes of the root group.
    pub fn root_attrs(&self) -> HashMap<String, String> {
        guard(&self.path, "", || {
            Ok(self
                .file
                .root()
                .attrs()
                .map(|attrs| {
                    attrs
                        .into_iter()
                        .filter_map(|(k, v)| attr_text(&v).map(|t| (k, t)))
                        .collect()
                })
                .unwrap_or_default())
        })
        .unwrap_or_default()
    }

    /// Opens `key` and checks its size claim; `None` when there is no such dataset.
    fn dataset(&self, key: &str) -> Result<Option<(hdf5_pure::Dataset, Vec<u64>, DType)>> {
        // `episode_N/key`: looked up in the cached group, not resolved from the root.
        let direct = match key.split_once('/') {
            Some((parent, name)) if !parent.is_empty() && !name.contains('/') => {
                match self.group(parent) {
                    Ok(g) => g.dataset(name),
                    Err(_) => self.file.dataset(key),
                }
            }
            _ => self.file.dataset(key),
        };
        let ds = match direct {
            Ok(ds) => ds,
            Err(e) if is_missing(&e) => return Ok(None),
            Err(H5Error::NotADataset(_)) => {
                return Err(self.err(key, "is a group; expected an array"));
            }
            Err(e) => return Err(self.h5_err(key, e)),
        };
        let shape = ds.shape().map_err(|e| self.h5_err(key, e))?;
        let dtype = ds.dtype().map_err(|e| self.h5_err(key, e))?;
        let elem = ds.element_size().map_err(|e| self.h5_err(key, e))?;
        let elems = shape
            .iter()
            .try_fold(1u64, |a, &d| a.checked_mul(d))
            .ok_or_else(|| self.err(key, format!("shape {shape:?} overflows")))?;
        // What reading it costs: the raw bytes, plus the f32 copy we keep.
        let bytes = elems.saturating_mul(elem.saturating_add(4));
        let total = self.claimed.get().saturating_add(bytes);
        if total > self.budget {
            return Err(self.err(
                key,
                format!(
                    "declares shape {shape:?} ({bytes} bytes decoded) but the file holds only {} bytes; \
                     refusing to allocate more than {} bytes for it",
                    (self.budget - MEMORY_FLOOR) / MAX_EXPANSION,
                    self.budget
                ),
            ));
        }
        self.claimed.set(total);
        Ok(Some((ds, shape, dtype)))
    }

    /// A float array with one row per transition: shape `(n, d…)` (or `(n,)`, read as
    /// width 1), float32 or float64 (converted to float32).
    pub fn matrix(&self, key: &str) -> Result<Option<Matrix>> {
        Ok(self
            .float_rows(key, |ds| ds.read_f32())?
            .map(|(width, row_shape, values)| Matrix {
                width,
                row_shape,
                values,
            }))
    }

    /// A float array with one row per transition, kept in `f64` (D4RL's `infos/qpos`,
    /// `infos/qvel`): `(width, values)`.
    pub fn matrix_f64(&self, key: &str) -> Result<Option<(usize, Vec<f64>)>> {
        Ok(self
            .float_rows(key, |ds| ds.read_f64())?
            .map(|(width, _, values)| (width, values)))
    }

    /// The float32 or float64 array `key` with one row per transition, decoded by `read`
    /// and checked against its shape: `(width, row shape, values)`.
    fn float_rows<T>(
        &self,
        key: &str,
        read: impl FnOnce(&hdf5_pure::Dataset) -> std::result::Result<Vec<T>, H5Error>,
    ) -> Result<Option<(usize, Vec<usize>, Vec<T>)>> {
        guard(&self.path, key, || {
            let Some((ds, shape, dtype)) = self.dataset(key)? else {
                return Ok(None);
            };
            if !matches!(dtype, DType::F32 | DType::F64) {
                return Err(self.err(
                    key,
                    format!("expected a float32 or float64 array, found dtype {dtype}"),
                ));
            }
            let (rows, row_shape) = row_shape(&shape)
                .ok_or_else(|| self.err(key, "is a scalar; expected one row per transition"))?;
            let width: usize = row_shape.iter().product();
            if width == 0 {
                return Err(self.err(key, format!("shape {shape:?} has empty rows")));
            }
            let values = read(&ds).map_err(|e| self.h5_err(key, e))?;
            if values.len() as u64 != rows.saturating_mul(width as u64) {
                return Err(self.err(
                    key,
                    format!("decoded {} values for shape {shape:?}", values.len()),
                ));
            }
            Ok(Some((width, row_shape, values)))
        })
    }

    /// A 1-D float array (`(n,)` or `(n, 1)`), e.g. `rewards`.
    pub fn vector(&self, key: &str) -> Result<Option<Vec<f32>>> {
        match self.matrix(key)? {
            None => Ok(None),
            Some(m) if m.width == 1 => Ok(Some(m.values)),
            Some(m) => Err(self.err(
                key,
                format!(
                    "rows of shape {:?}; expected one value per transition",
                    m.row_shape
                ),
            )),
        }
    }

    /// A 1-D integer array (`(n,)` or `(n, 1)`): Discrete observations or actions.
    pub fn ints(&self, key: &str) -> Result<Option<Vec<i64>>> {
        guard(&self.path, key, || {
            let Some((ds, shape, dtype)) = self.dataset(key)? else {
                return Ok(None);
            };
            if !matches!(
                dtype,
                DType::I8
                    | DType::I16
                    | DType::I32
                    | DType::I64
                    | DType::U8
                    | DType::U16
                    | DType::U32
            ) {
                return Err(self.err(
                    key,
                    format!("expected an integer array (a Discrete space), found dtype {dtype}"),
                ));
            }
            let rows = match row_shape(&shape) {
                Some((rows, rs)) if rs.iter().product::<usize>() == 1 => rows,
                _ => {
                    return Err(self.err(
                        key,
                        format!("shape {shape:?}; expected one integer per row"),
                    ));
                }
            };
            let values = ds.read_i64().map_err(|e| self.h5_err(key, e))?;
            if values.len() as u64 != rows {
                return Err(self.err(
                    key,
                    format!("decoded {} values for shape {shape:?}", values.len()),
                ));
            }
            Ok(Some(values))
        })
    }

    /// A 1-D boolean array: h5py's bool (an int8 enum FALSE/TRUE), or integers or floats
    /// that are all 0 or 1.
    pub fn bools(&self, key: &str) -> Result<Option<Vec<bool>>> {
        guard(&self.path, key, || {
            let Some((ds, shape, dtype)) = self.dataset(key)? else {
                return Ok(None);
            };
            let rows = match row_shape(&shape) {
                Some((rows, rs)) if rs.iter().product::<usize>() == 1 => rows,
                _ => {
                    return Err(self.err(
                        key,
                        format!("shape {shape:?}; expected one boolean per transition"),
                    ));
                }
            };
            let values: Vec<f64> = match &dtype {
                DType::Enum(names) if names.len() == 2 => ds
                    .read_u8()
                    .map_err(|e| self.h5_err(key, e))?
                    .into_iter()
                    .map(f64::from)
                    .collect(),
                DType::U8 | DType::I8 | DType::U16 | DType::I16 | DType::U32 | DType::I32 => ds
                    .read_i64()
                    .map_err(|e| self.h5_err(key, e))?
                    .into_iter()
                    .map(|x| x as f64)
                    .collect(),
                DType::F32 | DType::F64 => ds.read_f64().map_err(|e| self.h5_err(key, e))?,
                other => {
                    return Err(self.err(
                        key,
                        format!("expected a boolean array, found dtype {other}"),
                    ));
                }
            };
            if values.len() as u64 != rows {
                return Err(self.err(
                    key,
                    format!("decoded {} values for shape {shape:?}", values.len()),
                ));
            }
            to_bools(&values).map(Some).map_err(|(i, v)| {
                self.err(
                    key,
                    format!("value {v} at row {i} is not a boolean (expected 0 or 1)"),
                )
            })
        })
    }
}

/// Rows and the shape of one row: `(n, d…)` → `(n, [d…])`, `(n,)` → `(n, [1])`.
fn row_shape(shape: &[u64]) -> Option<(u64, Vec<usize>)> {
    let (&rows, rest) = shape.split_first()?;
    let rest: Option<Vec<usize>> = rest.iter().map(|&d| usize::try_from(d).ok()).collect();
    let rest = rest?;
    Some((rows, if rest.is_empty() { vec![1] } else { rest }))
}

/// 0/1 values as booleans; the first other value and its row otherwise.
pub(crate) fn to_bools(values: &[f64]) -> std::result::Result<Vec<bool>, (usize, f64)> {
    values
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            if v == 0.0 {
                Ok(false)
            } else if v == 1.0 {
                Ok(true)
            } else {
                Err((i, v))
            }
        })
        .collect()
}

fn attr_text(v: &AttrValue) -> Option<String> {
    if let Some(s) = v.as_str() {
        return Some(s.to_string());
    }
    if let Some(x) = v.as_i64() {
        return Some(x.to_string());
    }
    v.as_f64().map(|x| x.to_string())
}
