//! Rows of numbers held flat: an episode's states as one vector instead of one per state.
//!
//! In JSON the rows are an array of arrays (`[[1, 0.5], [0.25, 0]]`), as before; reading them
//! straight into one flat vector saves an allocation per state, which was a fifth of the parse
//! time of an episode upload. Rows of unequal widths are kept as read (with their widths), so
//! the validation can name the first row that does not fit.

use std::fmt;
use std::ops::Index;

use serde::de::{DeserializeSeed, SeqAccess, Visitor};
use serde::ser::SerializeSeq;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// Rows of f32 numbers, stored row after row in one vector.
#[derive(Clone, Default, PartialEq)]
pub struct Rows {
    values: Vec<f32>,
    /// The end of each row in `values`, kept only when the rows differ in width.
    ragged_ends: Option<Vec<usize>>,
    /// The number of rows.
    rows: usize,
    /// The width of every row when they are equal (else of the first).
    width: usize,
}

impl Rows {
    /// No rows.
    pub fn new() -> Self {
        Self::default()
    }

    /// No rows yet, with room for `rows` rows of `width` numbers.
    pub fn with_capacity(rows: usize, width: usize) -> Self {
        Self {
            values: Vec::with_capacity(rows * width),
            ..Self::default()
        }
    }

    /// The number of rows.
    pub fn len(&self) -> usize {
        self.rows
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }

    /// Appends a row.
    pub fn push(&mut self, row: &[f32]) {
        let start = self.values.len();
        self.values.extend_from_slice(row);
        self.end_row(start);
    }

    /// Closes the row whose numbers were appended to `values` from `start` on.
    fn end_row(&mut self, start: usize) {
        let width = self.values.len() - start;
        if self.rows == 0 {
            self.width = width;
        } else if width != self.width && self.ragged_ends.is_none() {
            self.ragged_ends = Some((1..=self.rows).map(|r| r * self.width).collect());
        }
        if let Some(ends) = &mut self.ragged_ends {
            ends.push(self.values.len());
        }
        self.rows += 1;
    }

    /// Row `j` (panics past the last row).
    pub fn row(&self, j: usize) -> &[f32] {
        assert!(j < self.rows, "row {j} of {}", self.rows);
        match &self.ragged_ends {
            None => &self.values[j * self.width..(j + 1) * self.width],
            Some(ends) => {
                let start = if j == 0 { 0 } else { ends[j - 1] };
                &self.values[start..ends[j]]
            }
        }
    }

    /// The last row, if any.
    pub fn last(&self) -> Option<&[f32]> {
        self.rows.checked_sub(1).map(|j| self.row(j))
    }

    /// The rows in order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = &[f32]> + '_ {
        (0..self.rows).map(|j| self.row(j))
    }

    /// The first row whose width is not `width`, with its width.
    pub fn first_row_not_of_width(&self, width: usize) -> Option<(usize, usize)> {
        match &self.ragged_ends {
            None => (self.rows > 0 && self.width != width).then_some((0, self.width)),
            Some(_) => self
                .iter()
                .enumerate()
                .find(|(_, row)| row.len() != width)
                .map(|(j, row)| (j, row.len())),
        }
    }

    /// Every number, row after row.
    pub fn into_values(self) -> Vec<f32> {
        self.values
    }
}

impl<R: AsRef<[f32]>> FromIterator<R> for Rows {
    fn from_iter<I: IntoIterator<Item = R>>(rows: I) -> Self {
        let mut out = Rows::new();
        for row in rows {
            out.push(row.as_ref());
        }
        out
    }
}

impl From<Vec<Vec<f32>>> for Rows {
    fn from(rows: Vec<Vec<f32>>) -> Self {
        rows.into_iter().collect()
    }
}

impl Index<usize> for Rows {
    type Output = [f32];

    fn index(&self, j: usize) -> &[f32] {
        self.row(j)
    }
}

impl fmt::Debug for Rows {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_list().entries(self.iter()).finish()
    }
}

impl Serialize for Rows {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut seq = serializer.serialize_seq(Some(self.rows))?;
        for row in self.iter() {
            seq.serialize_element(row)?;
        }
        seq.end()
    }
}

impl<'de> Deserialize<'de> for Rows {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        deserializer.deserialize_seq(RowsVisitor)
    }
}

struct RowsVisitor;

impl<'de> Visitor<'de> for RowsVisitor {
    type Value = Rows;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of arrays of numbers")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Rows, A::Error> {
        let mut rows = Rows::new();
        while seq.next_element_seed(AppendRow(&mut rows))?.is_some() {}
        Ok(rows)
    }
}

/// Reads one row onto the end of the flat vector.
struct AppendRow<'a>(&'a mut Rows);

impl<'de> DeserializeSeed<'de> for AppendRow<'_> {
    type Value = ();

    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<(), D::Error> {
        deserializer.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for AppendRow<'_> {
    type Value = ();

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of numbers")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        let rows = self.0;
        let start = rows.values.len();
        while let Some(x) = seq.next_element::<f32>()? {
            rows.values.push(x);
        }
        rows.end_row(start);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_read_and_write_as_arrays_of_arrays() {
        let rows: Rows = serde_json::from_str("[[1, 0.5], [0.25, 0], [2, 3]]").unwrap();
        assert_eq!(rows.len(), 3);
        assert_eq!(&rows[1], &[0.25, 0.0]);
        assert_eq!(rows.last(), Some(&[2.0, 3.0][..]));
        assert_eq!(rows.first_row_not_of_width(2), None);
        assert_eq!(rows.first_row_not_of_width(3), Some((0, 2)));
        assert_eq!(
            serde_json::to_string(&rows).unwrap(),
            "[[1.0,0.5],[0.25,0.0],[2.0,3.0]]"
        );
        assert_eq!(
            rows.clone().into_values(),
            vec![1.0, 0.5, 0.25, 0.0, 2.0, 3.0]
        );
        assert_eq!(
            rows,
            Rows::from(vec![vec![1.0, 0.5], vec![0.25, 0.0], vec![2.0, 3.0]])
        );
    }

    #[test]
    fn ragged_rows_are_kept_as_read_and_the_misfit_is_named() {
        let text = "[[1,2],[3,4],[5],[],[6,7,8]]";
        let rows: Rows = serde_json::from_str(text).unwrap();
        assert_eq!(rows.len(), 5);
        assert_eq!(rows.row(2), &[5.0]);
        assert!(rows.row(3).is_empty());
        assert_eq!(rows.row(4), &[6.0, 7.0, 8.0]);
        assert_eq!(rows.first_row_not_of_width(2), Some((2, 1)));
        assert_eq!(
            serde_json::to_string(&rows).unwrap(),
            "[[1.0,2.0],[3.0,4.0],[5.0],[],[6.0,7.0,8.0]]"
        );
        assert_eq!(rows.iter().collect::<Rows>(), rows);
    }

    #[test]
    fn empty_rows_and_empty_lists_are_told_apart() {
        let none: Rows = serde_json::from_str("[]").unwrap();
        assert!(none.is_empty());
        assert_eq!(none.first_row_not_of_width(5), None);
        let one_empty: Rows = serde_json::from_str("[[]]").unwrap();
        assert_eq!(one_empty.len(), 1);
        assert_eq!(one_empty.first_row_not_of_width(5), Some((0, 0)));
    }

    #[test]
    fn what_is_not_rows_of_numbers_is_refused() {
        for text in [
            "[1, 2]",
            "[[1, \"a\"]]",
            "{\"a\": 1}",
            "[[1], 2]",
            "[[[1]]]",
        ] {
            assert!(serde_json::from_str::<Rows>(text).is_err(), "{text}");
        }
    }
}
