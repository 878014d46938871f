//! Gymnasium-style observation and action spaces, and their JSON form in the metadata.

use serde::{Deserialize, Serialize};

use crate::{DatasetError, Result};

/// A space, serialised as Gymnasium-style JSON in `o2o.observation_space` and
/// `o2o.action_space`: `{"type":"Discrete","n":16,"start":0}` or
/// `{"type":"Box","shape":[11],"low":[...],"high":[...],"dtype":"float32"}`.
///
/// JSON has no infinity, so unbounded Box limits are written as the strings `"inf"` and
/// `"-inf"` (Gymnasium's `Box(-np.inf, np.inf)`); both strings and numbers are read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", deny_unknown_fields)]
pub enum Space {
    /// `gymnasium.spaces.Discrete(n, start)`: the integers `start .. start + n`.
    Discrete {
        /// Number of elements (at least 1).
        n: u64,
        /// Smallest element.
        #[serde(default)]
        start: i64,
    },
    /// `gymnasium.spaces.Box(low, high, shape, float32)`, stored flattened, row-major.
    Box {
        /// The shape; the dataset column holds `shape.iter().product()` floats per row.
        shape: Vec<usize>,
        /// Lower bound per element (flattened).
        #[serde(with = "bounds")]
        low: Vec<f32>,
        /// Upper bound per element (flattened).
        #[serde(with = "bounds")]
        high: Vec<f32>,
        /// Always `"float32"`: the only Box dtype of the format.
        #[serde(default = "float32")]
        dtype: String,
    },
}

fn float32() -> String {
    "float32".to_string()
}

impl Space {
    /// `Discrete(n)` starting at 0.
    pub fn discrete(n: u64) -> Self {
        Space::Discrete { n, start: 0 }
    }

    /// A flat `Box` with the given bounds.
    pub fn boxed(low: Vec<f32>, high: Vec<f32>) -> Self {
        Space::Box {
            shape: vec![low.len()],
            low,
            high,
            dtype: float32(),
        }
    }

    /// Number of scalar entries a value of this space takes in a row: 1 for Discrete.
    pub fn width(&self) -> usize {
        match self {
            Space::Discrete { .. } => 1,
            Space::Box { shape, .. } => shape.iter().product(),
        }
    }

    /// Whether the space is discrete.
    pub fn is_discrete(&self) -> bool {
        matches!(self, Space::Discrete { .. })
    }

    /// Checks that the space itself is well formed (`n ≥ 1`, bounds match the shape,
    /// `low ≤ high`, no NaN bounds).
    pub fn check(&self) -> std::result::Result<(), String> {
        match self {
            Space::Discrete { n, start } => {
                if *n == 0 {
                    return Err("Discrete space with n = 0".into());
                }
                if start.checked_add_unsigned(*n).is_none() {
                    return Err(format!("Discrete(n={n}, start={start}) overflows i64"));
                }
            }
            Space::Box {
                shape,
                low,
                high,
                dtype,
            } => {
                if dtype != "float32" {
                    return Err(format!(
                        "Box dtype {dtype:?}: only \"float32\" is supported"
                    ));
                }
                let width = shape
                    .iter()
                    .try_fold(1usize, |acc, &d| acc.checked_mul(d))
                    .ok_or_else(|| format!("Box shape {shape:?} overflows"))?;
                if width == 0 {
                    return Err(format!("Box shape {shape:?} has no elements"));
                }
                if low.len() != width || high.len() != width {
                    return Err(format!(
                        "Box of shape {shape:?} needs {width} bounds, has {} low and {} high",
                        low.len(),
                        high.len()
                    ));
                }
                for (i, (l, h)) in low.iter().zip(high).enumerate() {
                    if l.is_nan() || h.is_nan() || l > h {
                        return Err(format!(
                            "Box bound {i}: low {l} and high {h} are not ordered"
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// Parses the JSON form, naming `key` and `path` in the error.
    pub(crate) fn from_metadata(json: &str, key: &str, path: &std::path::Path) -> Result<Self> {
        let space: Space = serde_json::from_str(json).map_err(|e| DatasetError::Metadata {
            path: path.to_path_buf(),
            key: key.to_string(),
            message: format!("not a valid space description ({e}): {json}"),
        })?;
        space.check().map_err(|message| DatasetError::Metadata {
            path: path.to_path_buf(),
            key: key.to_string(),
            message,
        })?;
        Ok(space)
    }

    /// The JSON form written to the metadata.
    pub fn to_json(&self) -> String {
        // A Space always serialises: no maps with non-string keys, no NaN (written as strings).
        serde_json::to_string(self).unwrap_or_default()
    }
}

impl std::fmt::Display for Space {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Space::Discrete { n, start: 0 } => write!(f, "Discrete({n})"),
            Space::Discrete { n, start } => write!(f, "Discrete({n}, start={start})"),
            Space::Box {
                shape, low, high, ..
            } => {
                let lo = low.iter().cloned().fold(f32::INFINITY, f32::min);
                let hi = high.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                write!(f, "Box({lo}, {hi}, {shape:?}, float32)")
            }
        }
    }
}

mod bounds {
    use serde::{Deserialize, Deserializer, Serializer, de::Error, ser::SerializeSeq};

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Bound {
        Num(f64),
        Text(String),
    }

    pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
        let mut seq = s.serialize_seq(Some(v.len()))?;
        for x in v {
            if *x == f32::INFINITY {
                seq.serialize_element("inf")?;
            } else if *x == f32::NEG_INFINITY {
                seq.serialize_element("-inf")?;
            } else {
                seq.serialize_element(x)?;
            }
        }
        seq.end()
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        let raw = Vec::<Bound>::deserialize(d)?;
        raw.into_iter()
            .map(|b| match b {
                Bound::Num(x) => Ok(x as f32),
                Bound::Text(t) => match t.as_str() {
                    "inf" | "Infinity" | "+inf" => Ok(f32::INFINITY),
                    "-inf" | "-Infinity" => Ok(f32::NEG_INFINITY),
                    other => Err(D::Error::custom(format!("bound {other:?} is not a number"))),
                },
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_with_infinite_bounds_round_trips_through_json() {
        let s = Space::boxed(vec![f32::NEG_INFINITY, -1.0], vec![f32::INFINITY, 1.5]);
        let json = s.to_json();
        assert!(json.contains("\"-inf\""), "{json}");
        let back: Space = serde_json::from_str(&json).unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn discrete_json_is_gymnasium_style() {
        assert_eq!(
            Space::discrete(16).to_json(),
            r#"{"type":"Discrete","n":16,"start":0}"#
        );
        let parsed: Space = serde_json::from_str(r#"{"type":"Discrete","n":4}"#).unwrap();
        assert_eq!(parsed, Space::discrete(4));
    }

    #[test]
    fn malformed_spaces_are_rejected_by_check() {
        assert!(Space::discrete(0).check().is_err());
        let bad = Space::Box {
            shape: vec![3],
            low: vec![0.0; 2],
            high: vec![1.0; 3],
            dtype: float32(),
        };
        assert!(bad.check().unwrap_err().contains("needs 3 bounds"));
        assert!(Space::boxed(vec![1.0], vec![0.0]).check().is_err());
    }
}
