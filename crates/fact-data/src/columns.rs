//! Arrow column builders and readers for fact's features, tolerant on read of the encodings
//! LeRobot and pyarrow produce.

use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Int64Array, LargeBinaryArray,
    LargeListArray, ListArray, RecordBatch, StringArray, StructArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields};

use crate::DataError;

/// The list item field pyarrow writes.
pub fn item(dt: DataType) -> Arc<Field> {
    Arc::new(Field::new("item", dt, true))
}

/// `fixed_size_list<float32>[dim]`.
pub fn vector_type(dim: usize) -> DataType {
    DataType::FixedSizeList(item(DataType::Float32), dim as i32)
}

/// `list<list<float32>>` (read by LeRobot as an Array2D).
pub fn matrix_type() -> DataType {
    DataType::List(item(DataType::List(item(DataType::Float32))))
}

/// The Hugging Face `datasets` Image encoding: `struct<bytes: binary, path: string>`.
pub fn image_type() -> DataType {
    DataType::Struct(image_fields())
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// Rows of `dim` values as `fixed_size_list<float32>[dim]`.
pub fn vectors(values: Vec<f32>, dim: usize) -> ArrayRef {
    Arc::new(
        FixedSizeListArray::try_new(
            item(DataType::Float32),
            dim as i32,
            Arc::new(Float32Array::from(values)),
            None,
        )
        .expect("length is a multiple of dim"),
    )
}

/// Rows of `rows x cols` values as `list<list<float32>>`.
pub fn matrices(values: Vec<f32>, rows: usize, cols: usize) -> ArrayRef {
    let n_inner = values.len() / cols;
    let inner = ListArray::try_new(
        item(DataType::Float32),
        OffsetBuffer::from_lengths(std::iter::repeat_n(cols, n_inner)),
        Arc::new(Float32Array::from(values)),
        None,
    )
    .expect("consistent offsets");
    let outer = ListArray::try_new(
        item(DataType::List(item(DataType::Float32))),
        OffsetBuffer::from_lengths(std::iter::repeat_n(rows, n_inner / rows)),
        Arc::new(inner),
        None,
    )
    .expect("consistent offsets");
    Arc::new(outer)
}

/// PNG bytes as image structs with null paths.
pub fn images(pngs: &[&[u8]]) -> ArrayRef {
    let bytes: ArrayRef = Arc::new(BinaryArray::from_iter_values(pngs.iter().copied()));
    let path: ArrayRef = Arc::new(StringArray::new_null(pngs.len()));
    Arc::new(StructArray::try_new(image_fields(), vec![bytes, path], None).expect("equal lengths"))
}

/// A column by name, or an error naming the feature.
pub fn column<'a>(
    batch: &'a RecordBatch,
    name: &str,
    path: &str,
) -> Result<&'a ArrayRef, DataError> {
    batch
        .column_by_name(name)
        .ok_or_else(|| DataError::Feature {
            path: path.to_string(),
            feature: name.to_string(),
            message: "missing column".into(),
        })
}

fn wrong(path: &str, name: &str, want: &str, got: &DataType) -> DataError {
    DataError::Feature {
        path: path.to_string(),
        feature: name.to_string(),
        message: format!("expected {want}, found {got}"),
    }
}

fn f32_values<'a>(a: &'a ArrayRef, path: &str, name: &str) -> Result<&'a Float32Array, DataError> {
    a.as_any()
        .downcast_ref::<Float32Array>()
        .ok_or_else(|| wrong(path, name, "float32 values", a.data_type()))
}

/// Flattened rows of a 1-D float feature of `dim` values (`fixed_size_list` or `list`).
pub fn read_vectors(
    a: &ArrayRef,
    dim: usize,
    path: &str,
    name: &str,
) -> Result<Vec<f32>, DataError> {
    let (values, lens): (&ArrayRef, Vec<usize>) =
        if let Some(l) = a.as_any().downcast_ref::<FixedSizeListArray>() {
            (l.values(), vec![l.value_length() as usize; l.len()])
        } else if let Some(l) = a.as_any().downcast_ref::<ListArray>() {
            (l.values(), l.offsets().lengths().collect())
        } else if let Some(l) = a.as_any().downcast_ref::<LargeListArray>() {
            (l.values(), l.offsets().lengths().collect())
        } else {
            return Err(wrong(
                path,
                name,
                &format!("a list of {dim} float32"),
                a.data_type(),
            ));
        };
    if let Some(bad) = lens.iter().position(|&n| n != dim) {
        return Err(DataError::Feature {
            path: path.to_string(),
            feature: name.to_string(),
            message: format!("row {bad} has {} values, expected {dim}", lens[bad]),
        });
    }
    let offset = if let Some(l) = a.as_any().downcast_ref::<ListArray>() {
        l.offsets()[0] as usize
    } else {
        0
    };
    let v = f32_values(values, path, name)?;
    Ok(v.values()[offset..offset + dim * lens.len()].to_vec())
}

/// Flattened rows of a 2-D float feature `rows x cols` (`list<list<float32>>` or fixed-size
/// lists of fixed-size lists).
pub fn read_matrices(
    a: &ArrayRef,
    rows: usize,
    cols: usize,
    path: &str,
    name: &str,
) -> Result<Vec<f32>, DataError> {
    let n = a.len();
    let inner: ArrayRef = if let Some(l) = a.as_any().downcast_ref::<ListArray>() {
        if let Some(bad) = l.offsets().lengths().position(|k| k != rows) {
            return Err(DataError::Feature {
                path: path.to_string(),
                feature: name.to_string(),
                message: format!(
                    "row {bad} has {} sub-lists, expected {rows} (shape [{rows}, {cols}])",
                    l.value_length(bad)
                ),
            });
        }
        let start = l.offsets()[0] as usize;
        l.values().slice(start, n * rows)
    } else if let Some(l) = a.as_any().downcast_ref::<FixedSizeListArray>() {
        if l.value_length() as usize != rows {
            return Err(wrong(
                path,
                name,
                &format!("[{rows}, {cols}] float32"),
                a.data_type(),
            ));
        }
        l.values().clone()
    } else {
        return Err(wrong(
            path,
            name,
            &format!("a [{rows}, {cols}] list of lists of float32"),
            a.data_type(),
        ));
    };
    read_vectors(&inner, cols, path, name)
}

/// PNG bytes of an image feature (`struct<bytes, path>`, or plain binary).
pub fn read_images(a: &ArrayRef, path: &str, name: &str) -> Result<Vec<Vec<u8>>, DataError> {
    let bytes: &ArrayRef = match a.as_any().downcast_ref::<StructArray>() {
        Some(s) => s
            .column_by_name("bytes")
            .ok_or_else(|| wrong(path, name, "struct<bytes, path>", a.data_type()))?,
        None => a,
    };
    if let Some(b) = bytes.as_any().downcast_ref::<BinaryArray>() {
        Ok((0..b.len()).map(|i| b.value(i).to_vec()).collect())
    } else if let Some(b) = bytes.as_any().downcast_ref::<LargeBinaryArray>() {
        Ok((0..b.len()).map(|i| b.value(i).to_vec()).collect())
    } else {
        Err(wrong(path, name, "image bytes (binary)", bytes.data_type()))
    }
}

/// An int64 column as values.
pub fn read_i64(batch: &RecordBatch, name: &str, path: &str) -> Result<Vec<i64>, DataError> {
    let a = column(batch, name, path)?;
    a.as_any()
        .downcast_ref::<Int64Array>()
        .map(|v| v.values().to_vec())
        .ok_or_else(|| wrong(path, name, "int64", a.data_type()))
}

/// A float32 or float64 column as f64 values.
pub fn read_f64(batch: &RecordBatch, name: &str, path: &str) -> Result<Vec<f64>, DataError> {
    let a = column(batch, name, path)?;
    if let Some(v) = a.as_any().downcast_ref::<arrow_array::Float64Array>() {
        return Ok(v.values().to_vec());
    }
    a.as_any()
        .downcast_ref::<Float32Array>()
        .map(|v| v.values().iter().map(|&x| x as f64).collect())
        .ok_or_else(|| wrong(path, name, "float32 or float64", a.data_type()))
}

/// An integer column of any width as i64 values.
pub fn read_int(batch: &RecordBatch, name: &str, path: &str) -> Result<Vec<i64>, DataError> {
    let a = column(batch, name, path)?;
    arrow_cast_i64(a).ok_or_else(|| wrong(path, name, "an integer", a.data_type()))
}

fn arrow_cast_i64(a: &ArrayRef) -> Option<Vec<i64>> {
    use arrow_array::{Int32Array, Int64Array, UInt32Array, UInt64Array};
    let any = a.as_any();
    if let Some(v) = any.downcast_ref::<Int64Array>() {
        Some(v.values().to_vec())
    } else if let Some(v) = any.downcast_ref::<Int32Array>() {
        Some(v.values().iter().map(|&x| x as i64).collect())
    } else if let Some(v) = any.downcast_ref::<UInt64Array>() {
        Some(v.values().iter().map(|&x| x as i64).collect())
    } else {
        any.downcast_ref::<UInt32Array>()
            .map(|v| v.values().iter().map(|&x| x as i64).collect())
    }
}
