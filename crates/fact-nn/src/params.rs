//! Named access to a module's parameters: collection in a fixed visiting order, host-side
//! updates (the optimizer works on plain `f32` buffers), gradients, and safetensors files
//! whose errors name the file and the tensor.

use std::collections::BTreeMap;
use std::path::Path;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor, TensorData};
use safetensors::tensor::{Dtype, SafeTensors};

use crate::NnError;

/// A parameter's name (dotted module path, e.g. `expert.layers.0.attn.q.weight`) and shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParamInfo {
    /// Dotted path.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Whether the parameter is trained (false when frozen).
    pub trainable: bool,
}

#[derive(Default)]
struct PathStack(Vec<String>);

impl PathStack {
    fn enter(&mut self, name: &str) {
        self.0.push(name.to_string());
    }
    fn exit(&mut self) {
        self.0.pop();
    }
    fn name(&self) -> String {
        self.0.join(".")
    }
}

struct InfoVisitor {
    path: PathStack,
    out: Vec<ParamInfo>,
}

impl ModuleVisitor for InfoVisitor {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.enter(name);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.exit();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.out.push(ParamInfo {
            name: self.path.name(),
            shape: param.lazy_shape().to_vec(),
            trainable: param.is_require_grad(),
        });
    }
}

/// Every float parameter's name and shape, in visiting order.
pub fn param_info<M: Module>(module: &M) -> Vec<ParamInfo> {
    let mut v = InfoVisitor {
        path: PathStack::default(),
        out: Vec::new(),
    };
    module.visit(&mut v);
    v.out
}

struct ValueVisitor {
    out: Vec<Vec<f32>>,
}

impl ModuleVisitor for ValueVisitor {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.out.push(crate::to_vec(param.val()));
    }
}

/// Every float parameter's values, in visiting order.
pub fn param_values<M: Module>(module: &M) -> Vec<Vec<f32>> {
    let mut v = ValueVisitor { out: Vec::new() };
    module.visit(&mut v);
    v.out
}

struct GradVisitor<'a> {
    grads: &'a mut Gradients,
    out: Vec<Option<Vec<f32>>>,
}

impl ModuleVisitor for GradVisitor<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let g = if param.is_require_grad() {
            param.val().grad_remove(self.grads).map(crate::to_vec)
        } else {
            None
        };
        self.out.push(g);
    }
}

/// The gradient of every float parameter (None when frozen or not reached), in visiting order.
/// Consumes the parameters' entries in `grads`.
pub fn param_grads<M: Module>(module: &M, grads: &mut Gradients) -> Vec<Option<Vec<f32>>> {
    let mut v = GradVisitor {
        grads,
        out: Vec::new(),
    };
    module.visit(&mut v);
    v.out
}

struct SetMapper<'a> {
    values: &'a [Vec<f32>],
    index: usize,
}

impl ModuleMapper for SetMapper<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let values = &self.values[self.index];
        self.index += 1;
        param.map(|old| {
            let shape = old.dims();
            let trainable = old.is_require_grad();
            let t = Tensor::<D>::from_data(TensorData::new(values.clone(), shape), &old.device());
            if trainable { t.require_grad() } else { t }
        })
    }
}

/// Replace every float parameter's values, in visiting order (shapes must match; the caller
/// got `values` from [`param_values`] or checked them against [`param_info`]).
pub fn set_param_values<M: Module>(module: M, values: &[Vec<f32>]) -> M {
    let mut m = SetMapper { values, index: 0 };
    module.map(&mut m)
}

struct FreezeMapper<'a> {
    path: PathStack,
    keep_trainable: &'a dyn Fn(&str) -> bool,
}

impl ModuleMapper for FreezeMapper<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.enter(name);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.exit();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let train = (self.keep_trainable)(&self.path.name());
        param.set_require_grad(train)
    }
}

/// Freeze every parameter whose name `keep_trainable` rejects.
pub fn freeze_except<M: Module>(module: M, keep_trainable: &dyn Fn(&str) -> bool) -> M {
    let mut m = FreezeMapper {
        path: PathStack::default(),
        keep_trainable,
    };
    module.map(&mut m)
}

/// One tensor to write: name, shape, values.
pub struct TensorOut<'a> {
    /// Name in the file.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Values.
    pub values: &'a [f32],
}

/// A tensor read back.
#[derive(Debug, Clone)]
pub struct TensorIn {
    /// Shape.
    pub shape: Vec<usize>,
    /// Values.
    pub values: Vec<f32>,
    /// The dtype the file stored them in (`F32`, `BF16`, `F16`).
    pub dtype: &'static str,
}

/// Write tensors and string metadata to `path` atomically (temp file, fsync, rename).
///
/// The safetensors layout is written here rather than by the `safetensors` crate because its
/// serializer takes the metadata as a `HashMap`, whose order changes from run to run; this
/// writer orders tensors and metadata by name, so the same content gives the same bytes.
pub fn write_safetensors(
    path: &Path,
    tensors: &[TensorOut<'_>],
    metadata: &BTreeMap<String, String>,
) -> Result<(), NnError> {
    let mut order: Vec<&TensorOut<'_>> = tensors.iter().collect();
    order.sort_by(|a, b| a.name.cmp(&b.name));
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        let m: serde_json::Map<String, serde_json::Value> = metadata
            .iter()
            .map(|(k, v)| (k.clone(), serde_json::Value::String(v.clone())))
            .collect();
        header.insert("__metadata__".into(), serde_json::Value::Object(m));
    }
    let mut offset = 0usize;
    for t in &order {
        let n: usize = t.shape.iter().product();
        if n != t.values.len() {
            return Err(NnError::Format {
                path: path.display().to_string(),
                message: format!(
                    "tensor {}: {} values for shape {:?}",
                    t.name,
                    t.values.len(),
                    t.shape
                ),
            });
        }
        let end = offset + 4 * n;
        header.insert(
            t.name.clone(),
            serde_json::json!({"dtype": "F32", "shape": t.shape, "data_offsets": [offset, end]}),
        );
        offset = end;
    }
    // serde_json's Map is ordered by key (no preserve_order feature), so the header is stable.
    let mut head =
        serde_json::to_vec(&serde_json::Value::Object(header)).expect("header serialises");
    while !head.len().is_multiple_of(8) {
        head.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + head.len() + offset);
    out.extend_from_slice(&(head.len() as u64).to_le_bytes());
    out.extend_from_slice(&head);
    for t in &order {
        for v in t.values {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    atomic_write(path, &out)
}

/// Write `bytes` to `path` through a temporary file in the same folder and a rename, so a
/// reader sees the old file or the new one, never half of one.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), NnError> {
    fact_core::atomic_write(path, bytes).map_err(|e| NnError::Io {
        path: path.display().to_string(),
        source: e,
    })
}

/// Tensors by name.
pub type Tensors = BTreeMap<String, TensorIn>;
/// String metadata by key.
pub type Metadata = BTreeMap<String, String>;

/// Read every tensor and the metadata of a safetensors file.
pub fn read_safetensors(path: &Path) -> Result<(Tensors, Metadata), NnError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| NnError::Io {
        path: p.clone(),
        source: e,
    })?;
    parse_safetensors(&bytes, &p)
}

/// Every tensor and the metadata of safetensors `bytes`; errors name `p` (the file's path, or
/// what the bytes are). The `safetensors` crate checks the header's offsets against the buffer
/// before anything is sliced, so sizes cannot exceed the bytes given.
pub fn parse_safetensors(bytes: &[u8], p: &str) -> Result<(Tensors, Metadata), NnError> {
    let p = p.to_string();
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| NnError::Format {
        path: p.clone(),
        message: e.to_string(),
    })?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| NnError::Format {
        path: p.clone(),
        message: e.to_string(),
    })?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        let data = view.data();
        let dtype = match view.dtype() {
            Dtype::BF16 => "BF16",
            Dtype::F16 => "F16",
            _ => "F32",
        };
        let values = match view.dtype() {
            Dtype::F32 => data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            // bf16 is f32's upper half: exact.
            Dtype::BF16 => data
                .chunks_exact(2)
                .map(|c| f32::from_bits((u16::from_le_bytes([c[0], c[1]]) as u32) << 16))
                .collect(),
            Dtype::F16 => data
                .chunks_exact(2)
                .map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            other => {
                return Err(NnError::Dtype {
                    path: p,
                    name,
                    dtype: format!("{other:?}"),
                });
            }
        };
        out.insert(
            name,
            TensorIn {
                shape: view.shape().to_vec(),
                values,
                dtype,
            },
        );
    }
    let meta = header
        .metadata()
        .clone()
        .map(|m| m.into_iter().collect())
        .unwrap_or_default();
    Ok((out, meta))
}

/// IEEE half precision to f32, exactly (subnormals, infinities and NaN included).
fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x3ff) as u32;
    let bits = match (exp, man) {
        (0, 0) => sign,
        // Subnormal: man * 2^-24.
        (0, _) => {
            let v = man as f32 * f32::powi(2.0, -24);
            return if sign != 0 { -v } else { v };
        }
        (0x1f, 0) => sign | 0x7f80_0000,
        (0x1f, _) => sign | 0x7fc0_0000 | (man << 13),
        _ => sign | ((exp + 127 - 15) << 23) | (man << 13),
    };
    f32::from_bits(bits)
}

/// Take the module's parameters out of `tensors` under `prefix` (e.g. `"model."`), checking
/// that every parameter is there with its shape. Returns the values in visiting order.
pub fn values_for<M: Module>(
    module: &M,
    tensors: &mut BTreeMap<String, TensorIn>,
    prefix: &str,
    path: &Path,
) -> Result<Vec<Vec<f32>>, NnError> {
    let p = path.display().to_string();
    param_info(module)
        .into_iter()
        .map(|info| {
            let key = format!("{prefix}{}", info.name);
            let t = tensors.remove(&key).ok_or_else(|| NnError::Missing {
                path: p.clone(),
                name: key.clone(),
            })?;
            if t.shape != info.shape {
                return Err(NnError::Shape {
                    path: p.clone(),
                    name: key,
                    expected: info.shape,
                    got: t.shape,
                });
            }
            Ok(t.values)
        })
        .collect()
}

/// Load the module's parameters from `tensors` (under `prefix`) into `module`.
pub fn load_into<M: Module>(
    module: M,
    tensors: &mut BTreeMap<String, TensorIn>,
    prefix: &str,
    path: &Path,
) -> Result<M, NnError> {
    let values = values_for(&module, tensors, prefix, path)?;
    Ok(set_param_values(module, &values))
}

/// Copy into `target` every parameter of `source` with the same name and shape; returns the
/// updated module and the names of `target`'s parameters that had no match (for example a
/// force encoder added on top of a base model).
pub fn copy_matching<T: Module, S: Module>(target: T, source: &S) -> (T, Vec<String>) {
    let src: BTreeMap<String, (Vec<usize>, Vec<f32>)> = param_info(source)
        .into_iter()
        .zip(param_values(source))
        .map(|(i, v)| (i.name, (i.shape, v)))
        .collect();
    let mut unmatched = Vec::new();
    let values: Vec<Vec<f32>> = param_info(&target)
        .into_iter()
        .zip(param_values(&target))
        .map(|(info, own)| match src.get(&info.name) {
            Some((shape, v)) if *shape == info.shape => v.clone(),
            _ => {
                unmatched.push(info.name);
                own
            }
        })
        .collect();
    (set_param_values(target, &values), unmatched)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A safetensors file: the 8-byte header length, the JSON header, the data.
    fn file(header: &str, data: &[u8]) -> Vec<u8> {
        let mut b = (header.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(header.as_bytes());
        b.extend_from_slice(data);
        b
    }

    fn refused(bytes: &[u8]) -> String {
        match parse_safetensors(bytes, "crafted.safetensors") {
            Ok(_) => panic!("a crafted file was read"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn crafted_safetensors_headers_are_refused_before_any_allocation() {
        let good = file(
            r#"{"t":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#,
            &[0; 8],
        );
        let (t, _) = parse_safetensors(&good, "good").unwrap();
        assert_eq!(t["t"].values, [0.0, 0.0]);
        // A header length past the file's end, or that cannot be a length at all.
        for claim in [u64::MAX, good.len() as u64, 1 << 40] {
            let mut b = good.clone();
            b[..8].copy_from_slice(&claim.to_le_bytes());
            assert!(refused(&b).contains("crafted.safetensors"));
        }
        // Shapes whose element count overflows, or does not match the tensor's bytes.
        for shape in [
            "[4294967296,4294967296,16]",
            "[3]",
            "[18446744073709551615]",
        ] {
            let h = format!(r#"{{"t":{{"dtype":"F32","shape":{shape},"data_offsets":[0,8]}}}}"#);
            assert!(refused(&file(&h, &[0; 8])).contains("crafted.safetensors"));
        }
        // Offsets past the data, reversed, or overlapping another tensor.
        for offsets in ["[0,16]", "[8,0]", "[0,18446744073709551615]"] {
            let h = format!(r#"{{"t":{{"dtype":"F32","shape":[2],"data_offsets":{offsets}}}}}"#);
            assert!(refused(&file(&h, &[0; 8])).contains("crafted.safetensors"));
        }
        let h = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}}"#;
        assert!(refused(&file(h, &[0; 12])).contains("crafted.safetensors"));
        // A header that is not JSON, and a dtype the checkpoints never hold.
        assert!(refused(&file("{not json", &[])).contains("crafted.safetensors"));
        let h = r#"{"t":{"dtype":"F64","shape":[1],"data_offsets":[0,8]}}"#;
        assert!(refused(&file(h, &[0; 8])).contains("F64"));
    }

    #[test]
    fn half_precision_tensors_read_as_their_exact_f32_values() {
        // bf16: 1.0, -2.5, 65280 (0x477f), the smallest normal's upper half.
        let bf: [u16; 4] = [0x3f80, 0xc020, 0x477f, 0x0080];
        let data: Vec<u8> = bf.iter().flat_map(|h| h.to_le_bytes()).collect();
        let h = r#"{"t":{"dtype":"BF16","shape":[4],"data_offsets":[0,8]}}"#;
        let (t, _) = parse_safetensors(&file(h, &data), "bf16").unwrap();
        assert_eq!(t["t"].values, [1.0, -2.5, 65280.0, f32::MIN_POSITIVE]);
        // f16: 1.0, -2.0, 65504 (largest), 2^-24 (smallest subnormal), -0, inf.
        let f: [u16; 6] = [0x3c00, 0xc000, 0x7bff, 0x0001, 0x8000, 0x7c00];
        let data: Vec<u8> = f.iter().flat_map(|h| h.to_le_bytes()).collect();
        let h = r#"{"t":{"dtype":"F16","shape":[6],"data_offsets":[0,12]}}"#;
        let (t, _) = parse_safetensors(&file(h, &data), "f16").unwrap();
        let v = &t["t"].values;
        assert_eq!(v[..4], [1.0, -2.0, 65504.0, f32::powi(2.0, -24)]);
        assert!(v[4] == 0.0 && v[4].is_sign_negative());
        assert_eq!(v[5], f32::INFINITY);
        assert_eq!(f16_to_f32(0x7e00).to_bits() & 0x7fc0_0000, 0x7fc0_0000);
    }
}
