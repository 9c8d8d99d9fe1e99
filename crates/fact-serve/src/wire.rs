//! openpi's msgpack-numpy encoding (openpi-client `msgpack_numpy.py`): a numpy array travels as
//! a msgpack map with *bin* keys `{b"__ndarray__": True, b"data": <raw bytes>, b"dtype": "<f4",
//! b"shape": [..]}`, a numpy scalar as `{b"__npgeneric__": True, b"data": value, b"dtype": ..}`.
//! Object, void and complex dtypes are refused, as openpi refuses them.
//!
//! Decoding is strict and never panics: every length is checked against the declared shape
//! and dtype before a byte is read, nesting is bounded, and each error names what was wrong.

use rmpv::Value;

use crate::ServeError;

/// What is wrong with a msgpack-numpy value; the caller names the observation key it came from
/// ([`crate::ServeError::Request`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct WireError(pub String);

/// Deepest msgpack nesting accepted (an observation dict is 2 to 3 levels deep).
pub const MAX_DEPTH: usize = 16;

/// Most dimensions an array may declare.
pub const MAX_NDIM: usize = 8;

/// What kind of number a dtype holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// `b`: numpy bool (1 byte).
    Bool,
    /// `i`: signed integer.
    Int,
    /// `u`: unsigned integer.
    UInt,
    /// `f`: IEEE float.
    Float,
}

/// A numpy dtype string such as `<f4`, `|u1`, `>i8`, parsed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DType {
    /// Number kind.
    pub kind: Kind,
    /// Bytes per element.
    pub size: usize,
    /// Big-endian storage (`>`).
    pub big_endian: bool,
}

impl DType {
    /// numpy's `float32` (`<f4`).
    pub const F32: DType = DType {
        kind: Kind::Float,
        size: 4,
        big_endian: false,
    };

    /// Parse numpy's `dtype.str`; refuses objects, voids, complex, strings, dates and float16.
    pub fn parse(s: &str) -> Result<DType, WireError> {
        Self::parse_text(s).map_err(WireError)
    }

    fn parse_text(s: &str) -> Result<DType, String> {
        let b = s.as_bytes();
        if b.len() < 3 {
            return Err(format!(
                "dtype {s:?} is not a numpy dtype string such as \"<f4\""
            ));
        }
        let big_endian = match b[0] {
            b'<' | b'|' | b'=' => false,
            b'>' => true,
            _ => {
                return Err(format!(
                    "dtype {s:?}: unknown byte order {:?}",
                    b[0] as char
                ));
            }
        };
        let size: usize = s[2..]
            .parse()
            .map_err(|_| format!("dtype {s:?}: bad item size {:?}", &s[2..]))?;
        let kind = match b[1] {
            b'b' => Kind::Bool,
            b'i' => Kind::Int,
            b'u' => Kind::UInt,
            b'f' => Kind::Float,
            b'c' => return Err(format!("dtype {s:?} (complex) is not supported")),
            b'O' => return Err(format!("dtype {s:?} (object) is not supported")),
            b'V' => return Err(format!("dtype {s:?} (void) is not supported")),
            other => {
                return Err(format!(
                    "dtype {s:?} (kind {:?}) is not supported",
                    other as char
                ));
            }
        };
        let ok = match kind {
            Kind::Bool => size == 1,
            Kind::Int | Kind::UInt => matches!(size, 1 | 2 | 4 | 8),
            Kind::Float => matches!(size, 4 | 8),
        };
        if !ok {
            return Err(format!("dtype {s:?}: item size {size} is not supported"));
        }
        Ok(DType {
            kind,
            size,
            big_endian,
        })
    }

    /// numpy's string for it (`<f4`, `|u1`, ..).
    pub fn name(&self) -> String {
        let order = if self.size == 1 {
            '|'
        } else if self.big_endian {
            '>'
        } else {
            '<'
        };
        let kind = match self.kind {
            Kind::Bool => 'b',
            Kind::Int => 'i',
            Kind::UInt => 'u',
            Kind::Float => 'f',
        };
        format!("{order}{kind}{}", self.size)
    }

    /// Element `bytes` (exactly `size` long) as f64.
    fn value(&self, bytes: &[u8]) -> f64 {
        let mut buf = [0u8; 8];
        buf[..self.size].copy_from_slice(bytes);
        if self.big_endian {
            buf[..self.size].reverse();
        }
        match (self.kind, self.size) {
            (Kind::Float, 4) => f32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]]) as f64,
            (Kind::Float, _) => f64::from_le_bytes(buf),
            (Kind::UInt | Kind::Bool, _) => u64::from_le_bytes(buf) as f64,
            (Kind::Int, n) => {
                let shift = 64 - 8 * n as u32;
                ((i64::from_le_bytes(buf) << shift) >> shift) as f64
            }
        }
    }
}

/// A decoded numpy array: raw bytes with their dtype and shape (lengths already checked).
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// Element type.
    pub dtype: DType,
    /// Dimensions.
    pub shape: Vec<usize>,
    /// `product(shape) * dtype.size` bytes.
    pub data: Vec<u8>,
}

impl NdArray {
    /// A float32 array.
    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> NdArray {
        let mut data = Vec::with_capacity(values.len() * 4);
        for v in values {
            data.extend_from_slice(&v.to_le_bytes());
        }
        NdArray {
            dtype: DType::F32,
            shape,
            data,
        }
    }

    /// Element count.
    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.size
    }

    /// Whether it holds no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Every element as f32 (booleans and integers converted); refuses non-finite values.
    pub fn to_f32(&self) -> Result<Vec<f32>, WireError> {
        let mut out = Vec::with_capacity(self.len());
        for (i, c) in self.data.chunks_exact(self.dtype.size).enumerate() {
            let v = self.dtype.value(c) as f32;
            if !v.is_finite() {
                return Err(WireError(format!("element {i} is {v}")));
            }
            out.push(v);
        }
        Ok(out)
    }

    /// The msgpack map openpi's `pack_array` writes.
    pub fn to_value(&self) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (
                Value::Binary(b"data".to_vec()),
                Value::Binary(self.data.clone()),
            ),
            (
                Value::Binary(b"dtype".to_vec()),
                Value::String(self.dtype.name().into()),
            ),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(self.shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ])
    }

    /// An array from its msgpack map; `None` when `v` is not an `__ndarray__` map.
    pub fn from_value(v: &Value) -> Option<Result<NdArray, WireError>> {
        let Value::Map(m) = v else { return None };
        get(m, "__ndarray__")?;
        Some(Self::parse_map(m).map_err(WireError))
    }

    fn parse_map(m: &[(Value, Value)]) -> Result<NdArray, String> {
        let dtype = match get(m, "dtype") {
            Some(Value::String(s)) => {
                DType::parse_text(s.as_str().ok_or("dtype is not valid UTF-8")?)?
            }
            Some(Value::Binary(b)) => {
                DType::parse_text(std::str::from_utf8(b).map_err(|_| "dtype is not valid UTF-8")?)?
            }
            Some(other) => return Err(format!("dtype must be a string, got {}", kind_of(other))),
            None => return Err("array without dtype".into()),
        };
        let shape = match get(m, "shape") {
            Some(Value::Array(dims)) => {
                if dims.len() > MAX_NDIM {
                    return Err(format!("{} dimensions (at most {MAX_NDIM})", dims.len()));
                }
                dims.iter()
                    .map(|d| {
                        d.as_u64()
                            .and_then(|d| usize::try_from(d).ok())
                            .ok_or_else(|| format!("shape entry {d} is not a size"))
                    })
                    .collect::<Result<Vec<usize>, String>>()?
            }
            Some(other) => return Err(format!("shape must be a list, got {}", kind_of(other))),
            None => return Err("array without shape".into()),
        };
        let data = match get(m, "data") {
            Some(Value::Binary(b)) => b,
            Some(other) => return Err(format!("data must be bytes, got {}", kind_of(other))),
            None => return Err("array without data".into()),
        };
        let expected = shape
            .iter()
            .try_fold(dtype.size, |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| format!("shape {shape:?} overflows"))?;
        if data.len() != expected {
            return Err(format!(
                "{} data bytes do not make shape {shape:?} of {} ({expected} bytes)",
                data.len(),
                dtype.name()
            ));
        }
        Ok(NdArray {
            dtype,
            shape,
            data: data.clone(),
        })
    }
}

/// A scalar as f64: a plain msgpack number or bool, or a numpy scalar (`__npgeneric__`).
pub fn scalar(v: &Value) -> Result<f64, WireError> {
    scalar_text(v).map_err(WireError)
}

fn scalar_text(v: &Value) -> Result<f64, String> {
    match v {
        Value::Boolean(b) => Ok(*b as u8 as f64),
        Value::Integer(i) => i
            .as_i64()
            .map(|i| i as f64)
            .or_else(|| i.as_u64().map(|u| u as f64))
            .ok_or_else(|| "integer out of range".into()),
        Value::F32(f) => Ok(*f as f64),
        Value::F64(f) => Ok(*f),
        Value::Map(m) if get(m, "__npgeneric__").is_some() => match get(m, "data") {
            Some(
                inner @ (Value::Boolean(_) | Value::Integer(_) | Value::F32(_) | Value::F64(_)),
            ) => scalar_text(inner),
            _ => Err("numpy scalar without a numeric data field".into()),
        },
        other => Err(format!("expected a number, got {}", kind_of(other))),
    }
}

/// An unsigned integer scalar (plain or numpy), exactly.
pub fn uint(v: &Value) -> Result<u64, WireError> {
    uint_text(v).map_err(WireError)
}

fn uint_text(v: &Value) -> Result<u64, String> {
    let inner = match v {
        Value::Map(m) if get(m, "__npgeneric__").is_some() => {
            get(m, "data").ok_or("numpy scalar without data")?
        }
        other => other,
    };
    match inner {
        Value::Integer(i) => i
            .as_u64()
            .ok_or_else(|| format!("{i} is not an unsigned integer")),
        other => Err(format!(
            "expected an unsigned integer, got {}",
            kind_of(other)
        )),
    }
}

/// The value under `key` in a msgpack map whose keys are strings or bytes.
pub fn get<'a>(m: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    m.iter().find_map(|(k, v)| match k {
        Value::String(s) if s.as_str() == Some(key) => Some(v),
        Value::Binary(b) if b.as_slice() == key.as_bytes() => Some(v),
        _ => None,
    })
}

/// A map key as text (bytes shown lossily), for error messages and key lists.
pub fn key_text(k: &Value) -> String {
    match k {
        Value::String(s) => s.as_str().unwrap_or("<invalid utf-8>").to_string(),
        Value::Binary(b) => String::from_utf8_lossy(b).into_owned(),
        other => format!("<{}>", kind_of(other)),
    }
}

/// A short name of a value's msgpack type.
pub fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "bool",
        Value::Integer(_) => "integer",
        Value::F32(_) | Value::F64(_) => "float",
        Value::String(_) => "string",
        Value::Binary(_) => "bytes",
        Value::Array(_) => "list",
        Value::Map(m) if get(m, "__ndarray__").is_some() => "array",
        Value::Map(_) => "map",
        Value::Ext(..) => "extension",
    }
}

/// Decode one msgpack message (the whole frame must be one value).
pub fn unpack(bytes: &[u8]) -> Result<Value, ServeError> {
    let mut rd = bytes;
    let v = rmpv::decode::read_value_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| ServeError::Msgpack(e.to_string()))?;
    if !rd.is_empty() {
        return Err(ServeError::Msgpack(format!(
            "{} bytes after the message",
            rd.len()
        )));
    }
    Ok(v)
}

/// Encode one msgpack message.
pub fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    rmpv::encode::write_value(&mut out, v).expect("msgpack into memory");
    out
}

/// A string-keyed msgpack map.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::String(k.into()), v))
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_round_trip_and_convert_every_dtype() {
        let a = NdArray::from_f32(vec![2, 3], &[1.0, -2.5, 3.0, 0.0, 7.25, -1.0]);
        let back = NdArray::from_value(&unpack(&pack(&a.to_value())).unwrap())
            .unwrap()
            .unwrap();
        assert_eq!(back, a);
        assert_eq!(
            back.to_f32().unwrap(),
            vec![1.0, -2.5, 3.0, 0.0, 7.25, -1.0]
        );
        let cases: [(&str, Vec<u8>, f32); 6] = [
            ("|u1", vec![200], 200.0),
            ("|i1", vec![0xff], -1.0),
            ("<i2", (-300i16).to_le_bytes().to_vec(), -300.0),
            (">i4", (-7i32).to_be_bytes().to_vec(), -7.0),
            ("<f8", 0.5f64.to_le_bytes().to_vec(), 0.5),
            ("|b1", vec![1], 1.0),
        ];
        for (dtype, data, want) in cases {
            let arr = Value::Map(vec![
                (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
                (Value::Binary(b"data".to_vec()), Value::Binary(data)),
                (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
                (
                    Value::Binary(b"shape".to_vec()),
                    Value::Array(vec![Value::from(1)]),
                ),
            ]);
            let a = NdArray::from_value(&arr).unwrap().unwrap();
            assert_eq!(a.to_f32().unwrap(), vec![want], "{dtype}");
            assert_eq!(a.dtype.name(), dtype);
        }
    }

    #[test]
    fn bad_arrays_are_named() {
        for (dtype, why) in [
            ("<c8", "complex"),
            ("|O", "not a numpy dtype"),
            ("|O8", "object"),
            ("|V4", "void"),
            ("<f2", "item size 2"),
            ("xf4", "byte order"),
        ] {
            let err = DType::parse(dtype).unwrap_err().to_string();
            assert!(err.contains(why), "{dtype}: {err}");
        }
        let arr = |shape: Vec<u64>, data: usize| {
            Value::Map(vec![
                (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
                (
                    Value::Binary(b"data".to_vec()),
                    Value::Binary(vec![0; data]),
                ),
                (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
                (
                    Value::Binary(b"shape".to_vec()),
                    Value::Array(shape.into_iter().map(Value::from).collect()),
                ),
            ])
        };
        let e = NdArray::from_value(&arr(vec![2, 2], 12))
            .unwrap()
            .unwrap_err()
            .to_string();
        assert!(e.contains("12 data bytes") && e.contains("16 bytes"), "{e}");
        let e = NdArray::from_value(&arr(vec![u64::MAX, 4], 0))
            .unwrap()
            .unwrap_err()
            .to_string();
        assert!(e.contains("overflows"), "{e}");
        assert!(NdArray::from_value(&map(vec![("x", Value::Nil)])).is_none());
        let nan = NdArray::from_f32(vec![2], &[1.0, f32::NAN]);
        assert!(nan.to_f32().unwrap_err().0.contains("element 1"));
    }

    #[test]
    fn scalars_plain_and_numpy() {
        assert_eq!(scalar(&Value::from(3)).unwrap(), 3.0);
        assert_eq!(scalar(&Value::Boolean(true)).unwrap(), 1.0);
        let np = Value::Map(vec![
            (
                Value::Binary(b"__npgeneric__".to_vec()),
                Value::Boolean(true),
            ),
            (Value::Binary(b"data".to_vec()), Value::from(u64::MAX)),
            (Value::Binary(b"dtype".to_vec()), Value::from("<u8")),
        ]);
        assert_eq!(uint(&np).unwrap(), u64::MAX);
        assert!(uint(&Value::from(-1)).is_err());
        assert!(scalar(&Value::from("x")).unwrap_err().0.contains("string"));
    }

    #[test]
    fn truncated_trailing_and_deep_messages_are_refused() {
        let bytes = pack(&map(vec![("a", Value::from(1))]));
        assert!(unpack(&bytes[..bytes.len() - 1]).is_err());
        let mut extra = bytes.clone();
        extra.push(0xc0);
        assert!(
            unpack(&extra)
                .unwrap_err()
                .to_string()
                .contains("1 bytes after")
        );
        let mut deep = Value::Nil;
        for _ in 0..(MAX_DEPTH + 4) {
            deep = Value::Array(vec![deep]);
        }
        assert!(unpack(&pack(&deep)).is_err());
    }
}
