//! Observation and action columns: one contiguous buffer per column, never rows of structs.

use crate::Space;

/// One value of a space: what an environment returns and a policy takes.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// An element of a Discrete space.
    Discrete(i64),
    /// An element of a Box space, flattened.
    Box(Vec<f32>),
}

/// A borrowed [`Value`], as stored in a [`Column`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ValueRef<'a> {
    /// An element of a Discrete space.
    Discrete(i64),
    /// An element of a Box space, flattened.
    Box(&'a [f32]),
}

impl ValueRef<'_> {
    /// The owned value.
    pub fn to_owned(self) -> Value {
        match self {
            ValueRef::Discrete(x) => Value::Discrete(x),
            ValueRef::Box(x) => Value::Box(x.to_vec()),
        }
    }
}

impl Value {
    /// The borrowed form.
    pub fn as_ref(&self) -> ValueRef<'_> {
        match self {
            Value::Discrete(x) => ValueRef::Discrete(*x),
            Value::Box(x) => ValueRef::Box(x),
        }
    }
}

/// A column of observations or actions: Int64 for Discrete spaces, FixedSizeList<Float32>
/// of a fixed width for Box spaces (DESIGN.md, "Dataset format").
#[derive(Debug, Clone, PartialEq)]
pub enum Column {
    /// One integer per row.
    Discrete(Vec<i64>),
    /// `width` floats per row, row-major in `values`.
    Box {
        /// Floats per row.
        width: usize,
        /// `len × width` floats.
        values: Vec<f32>,
    },
}

impl Column {
    /// An empty column of the kind `space` needs, with room for `rows` rows.
    pub fn for_space(space: &Space, rows: usize) -> Self {
        match space {
            Space::Discrete { .. } => Column::Discrete(Vec::with_capacity(rows)),
            Space::Box { .. } => {
                let width = space.width();
                Column::Box {
                    width,
                    values: Vec::with_capacity(rows.saturating_mul(width)),
                }
            }
        }
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        match self {
            Column::Discrete(v) => v.len(),
            Column::Box { width, values } => values.len() / (*width).max(1),
        }
    }

    /// Whether the column has no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Scalars per row (1 for Discrete).
    pub fn width(&self) -> usize {
        match self {
            Column::Discrete(_) => 1,
            Column::Box { width, .. } => *width,
        }
    }

    /// Row `i`, or `None` past the end.
    pub fn get(&self, i: usize) -> Option<ValueRef<'_>> {
        match self {
            Column::Discrete(v) => v.get(i).map(|x| ValueRef::Discrete(*x)),
            Column::Box { width, values } => {
                let start = i.checked_mul(*width)?;
                values.get(start..start + width).map(ValueRef::Box)
            }
        }
    }

    /// Appends one value; `false` (and nothing appended) when its kind or width is wrong.
    pub fn push(&mut self, value: ValueRef<'_>) -> bool {
        match (self, value) {
            (Column::Discrete(v), ValueRef::Discrete(x)) => v.push(x),
            (Column::Box { width, values }, ValueRef::Box(x)) if x.len() == *width => {
                values.extend_from_slice(x)
            }
            _ => return false,
        }
        true
    }

    /// Whether the column's kind and width fit `space`.
    pub fn fits(&self, space: &Space) -> bool {
        match (self, space) {
            (Column::Discrete(_), Space::Discrete { .. }) => true,
            (Column::Box { width, .. }, Space::Box { .. }) => *width == space.width(),
            _ => false,
        }
    }
}
