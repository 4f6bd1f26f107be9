//! Parquet files read into plain columns (arrow-rs `parquet`), one column per field.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int8Type, Int16Type, Int32Type, Int64Type, UInt8Type, UInt16Type,
    UInt32Type, UInt64Type,
};
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::error::{DataError, Result};

/// The values of one column, flattened row-major over rows and the elements of each row.
#[derive(Debug, Clone, PartialEq)]
pub enum ColumnData {
    /// float32 values.
    F32(Vec<f32>),
    /// float64 values.
    F64(Vec<f64>),
    /// Integer values (any arrow integer type, widened).
    I64(Vec<i64>),
    /// Booleans.
    Bool(Vec<bool>),
    /// One string per row.
    Str(Vec<String>),
    /// A list of strings per row (e.g. the episodes' `tasks`).
    StrList(Vec<Vec<String>>),
    /// Encoded image bytes per row (HF `Image` struct `{bytes, path}`).
    Image(Vec<Vec<u8>>),
}

impl ColumnData {
    /// Number of stored elements.
    pub fn len(&self) -> usize {
        match self {
            Self::F32(v) => v.len(),
            Self::F64(v) => v.len(),
            Self::I64(v) => v.len(),
            Self::Bool(v) => v.len(),
            Self::Str(v) => v.len(),
            Self::StrList(v) => v.len(),
            Self::Image(v) => v.len(),
        }
    }

    /// True when no element is stored.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn empty_like(dtype: &DataType) -> Option<Self> {
        Some(match dtype {
            DataType::Float32 | DataType::Float16 => Self::F32(Vec::new()),
            DataType::Float64 => Self::F64(Vec::new()),
            DataType::Boolean => Self::Bool(Vec::new()),
            DataType::Int8
            | DataType::Int16
            | DataType::Int32
            | DataType::Int64
            | DataType::UInt8
            | DataType::UInt16
            | DataType::UInt32
            | DataType::UInt64 => Self::I64(Vec::new()),
            DataType::List(f) | DataType::LargeList(f) | DataType::FixedSizeList(f, _) => {
                match f.data_type() {
                    DataType::Utf8 | DataType::LargeUtf8 => Self::StrList(Vec::new()),
                    inner => return Self::empty_like(inner),
                }
            }
            DataType::Utf8 | DataType::LargeUtf8 => Self::Str(Vec::new()),
            DataType::Struct(fields) if fields.iter().any(|f| f.name() == "bytes") => {
                Self::Image(Vec::new())
            }
            _ => return None,
        })
    }
}

/// One column: its data and the shape of one row's value (`[]` for scalars).
#[derive(Debug, Clone, PartialEq)]
pub struct Column {
    /// Shape of one row (`[]` scalar, `[n]` list, nested lists give their nested shape).
    pub row_shape: Vec<usize>,
    /// The values of all rows.
    pub data: ColumnData,
}

impl Column {
    /// Elements per row (1 for scalars, strings and images).
    pub fn width(&self) -> usize {
        self.row_shape.iter().product()
    }
}

/// A parquet file held in memory as columns.
#[derive(Debug, Clone)]
pub struct Table {
    /// Where it was read from.
    pub path: PathBuf,
    /// Rows in the file.
    pub num_rows: usize,
    /// Columns by name.
    pub columns: BTreeMap<String, Column>,
}

impl Table {
    /// Reads a parquet file, all columns. Columns of unsupported arrow types are skipped.
    /// A malformed file is an error naming it: the parquet crate asserts on some corrupt
    /// metadata (found by `tests/fuzz.rs`), so a panic inside it is caught and reported.
    pub fn read(path: &Path) -> Result<Self> {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| Self::read_unguarded(path)))
            .unwrap_or_else(|_| {
                Err(DataError::Parquet {
                    path: path.to_path_buf(),
                    reason: "the parquet reader panicked on malformed input".into(),
                })
            })
    }

    fn read_unguarded(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                DataError::MissingFile { path: path.to_path_buf(), what: "parquet file".into() }
            } else {
                DataError::io(path, e)
            }
        })?;
        let perr = |e: parquet::errors::ParquetError| DataError::Parquet {
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(perr)?;
        let reader = builder.with_batch_size(8192).build().map_err(perr)?;
        let mut columns: BTreeMap<String, Column> = BTreeMap::new();
        let mut num_rows = 0usize;
        for batch in reader {
            let batch = batch.map_err(|e| DataError::Parquet {
                path: path.to_path_buf(),
                reason: e.to_string(),
            })?;
            append_batch(path, &batch, &mut columns)?;
            num_rows += batch.num_rows();
        }
        Ok(Self { path: path.to_path_buf(), num_rows, columns })
    }

    /// The column `name`, or a schema error naming the file.
    pub fn column(&self, name: &str) -> Result<&Column> {
        self.columns
            .get(name)
            .ok_or_else(|| DataError::schema(&self.path, name, "column is missing"))
    }

    /// The integer column `name` as scalars, one per row.
    pub fn i64s(&self, name: &str) -> Result<&[i64]> {
        let c = self.column(name)?;
        match (&c.data, c.width()) {
            (ColumnData::I64(v), 1) => Ok(v),
            (ColumnData::I64(v), 0) if v.is_empty() => Ok(v),
            _ => Err(DataError::schema(&self.path, name, "expected an integer scalar column")),
        }
    }

    /// The float column `name` widened to f64, one value per row.
    pub fn f64s(&self, name: &str) -> Result<Vec<f64>> {
        let c = self.column(name)?;
        match (&c.data, c.width()) {
            (ColumnData::F64(v), 1) => Ok(v.clone()),
            (ColumnData::F32(v), 1) => Ok(v.iter().map(|&x| f64::from(x)).collect()),
            (ColumnData::I64(v), 1) => Ok(v.iter().map(|&x| x as f64).collect()),
            _ => Err(DataError::schema(&self.path, name, "expected a float scalar column")),
        }
    }
}

fn append_batch(
    path: &Path,
    batch: &RecordBatch,
    columns: &mut BTreeMap<String, Column>,
) -> Result<()> {
    let schema = batch.schema();
    for (field, array) in schema.fields().iter().zip(batch.columns()) {
        let name = field.name();
        let Some(empty) = ColumnData::empty_like(array.data_type()) else {
            // Unknown types (e.g. maps) are not LeRobot features; keep the table readable.
            continue;
        };
        let col = columns
            .entry(name.clone())
            .or_insert_with(|| Column { row_shape: Vec::new(), data: empty });
        append_column(path, name, array.as_ref(), col)?;
    }
    Ok(())
}

fn append_column(path: &Path, name: &str, array: &dyn Array, col: &mut Column) -> Result<()> {
    let first = col.data.is_empty() && col.row_shape.is_empty();
    match (&mut col.data, array.data_type()) {
        (ColumnData::Str(out), DataType::Utf8 | DataType::LargeUtf8) => {
            for i in 0..array.len() {
                out.push(string_at(path, name, array, i)?);
            }
            return Ok(());
        }
        (ColumnData::StrList(out), _) => {
            for i in 0..array.len() {
                let child = list_value(array, i)
                    .ok_or_else(|| DataError::schema(path, name, "expected a list of strings"))?;
                let mut row = Vec::with_capacity(child.len());
                for j in 0..child.len() {
                    row.push(string_at(path, name, child.as_ref(), j)?);
                }
                out.push(row);
            }
            return Ok(());
        }
        (ColumnData::Image(out), DataType::Struct(_)) => {
            let s = array.as_struct();
            let bytes = s
                .column_by_name("bytes")
                .ok_or_else(|| DataError::schema(path, name, "image struct has no `bytes`"))?;
            for i in 0..array.len() {
                if array.is_null(i) || bytes.is_null(i) {
                    return Err(DataError::schema(path, name, format!("null image at row {i}")));
                }
                let b = match bytes.data_type() {
                    DataType::Binary => bytes.as_binary::<i32>().value(i).to_vec(),
                    DataType::LargeBinary => bytes.as_binary::<i64>().value(i).to_vec(),
                    DataType::BinaryView => bytes.as_binary_view().value(i).to_vec(),
                    other => {
                        return Err(DataError::schema(
                            path,
                            name,
                            format!("image bytes have type {other}, expected binary"),
                        ));
                    }
                };
                out.push(b);
            }
            return Ok(());
        }
        _ => {}
    }
    for row in 0..array.len() {
        let mut shape = Vec::new();
        append_elem(path, name, array, row, &mut col.data, &mut shape, 0)?;
        if first && row == 0 {
            col.row_shape = shape;
        } else if shape != col.row_shape {
            return Err(DataError::schema(
                path,
                name,
                format!("row {row} has shape {shape:?}, earlier rows {:?}", col.row_shape),
            ));
        }
    }
    Ok(())
}

fn string_at(path: &Path, name: &str, array: &dyn Array, i: usize) -> Result<String> {
    if array.is_null(i) {
        return Err(DataError::schema(path, name, format!("null string at row {i}")));
    }
    match array.data_type() {
        DataType::Utf8 => Ok(array.as_string::<i32>().value(i).to_string()),
        DataType::LargeUtf8 => Ok(array.as_string::<i64>().value(i).to_string()),
        other => Err(DataError::schema(path, name, format!("expected strings, found {other}"))),
    }
}

fn list_value(array: &dyn Array, i: usize) -> Option<arrow_array::ArrayRef> {
    match array.data_type() {
        DataType::List(_) => Some(array.as_list::<i32>().value(i)),
        DataType::LargeList(_) => Some(array.as_list::<i64>().value(i)),
        DataType::FixedSizeList(_, _) => Some(array.as_fixed_size_list().value(i)),
        _ => None,
    }
}

/// Appends element `row` of `array` (a scalar or a nested list) and records its shape.
fn append_elem(
    path: &Path,
    name: &str,
    array: &dyn Array,
    row: usize,
    out: &mut ColumnData,
    shape: &mut Vec<usize>,
    depth: usize,
) -> Result<()> {
    if array.is_null(row) {
        return Err(DataError::schema(path, name, format!("null value at row {row}")));
    }
    if let Some(child) = list_value(array, row) {
        let n = child.len();
        if shape.len() == depth {
            shape.push(n);
        } else if shape[depth] != n {
            return Err(DataError::schema(path, name, format!("ragged nested list at row {row}")));
        }
        for j in 0..n {
            append_elem(path, name, child.as_ref(), j, out, shape, depth + 1)?;
        }
        return Ok(());
    }
    macro_rules! int {
        ($t:ty, $v:ident) => {
            $v.push(i64::try_from(array.as_primitive::<$t>().value(row)).unwrap_or(i64::MAX))
        };
    }
    match (out, array.data_type()) {
        (ColumnData::F32(v), DataType::Float32) => {
            v.push(array.as_primitive::<Float32Type>().value(row))
        }
        (ColumnData::F32(v), DataType::Float16) => {
            v.push(array.as_primitive::<arrow_array::types::Float16Type>().value(row).to_f32())
        }
        (ColumnData::F64(v), DataType::Float64) => {
            v.push(array.as_primitive::<Float64Type>().value(row))
        }
        (ColumnData::Bool(v), DataType::Boolean) => v.push(array.as_boolean().value(row)),
        (ColumnData::I64(v), DataType::Int8) => int!(Int8Type, v),
        (ColumnData::I64(v), DataType::Int16) => int!(Int16Type, v),
        (ColumnData::I64(v), DataType::Int32) => int!(Int32Type, v),
        (ColumnData::I64(v), DataType::Int64) => int!(Int64Type, v),
        (ColumnData::I64(v), DataType::UInt8) => int!(UInt8Type, v),
        (ColumnData::I64(v), DataType::UInt16) => int!(UInt16Type, v),
        (ColumnData::I64(v), DataType::UInt32) => int!(UInt32Type, v),
        (ColumnData::I64(v), DataType::UInt64) => int!(UInt64Type, v),
        (_, other) => {
            return Err(DataError::schema(
                path,
                name,
                format!("type {other} changes between record batches or is unsupported"),
            ));
        }
    }
    Ok(())
}
