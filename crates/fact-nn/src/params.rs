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

struct TrainableVisitor {
    out: Vec<Vec<f32>>,
}

impl ModuleVisitor for TrainableVisitor {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if param.is_require_grad() {
            self.out.push(crate::to_vec(param.val()));
        }
    }
}

/// The values of the trainable parameters only, in visiting order: what an optimiser keeps
/// when most of a large model is frozen (LoRA post-training), without a host copy of the rest.
pub fn trainable_values<M: Module>(module: &M) -> Vec<Vec<f32>> {
    let mut v = TrainableVisitor { out: Vec::new() };
    module.visit(&mut v);
    v.out
}

struct TrainableGradVisitor<'a> {
    grads: &'a mut Gradients,
    out: Vec<Option<Vec<f32>>>,
}

impl ModuleVisitor for TrainableGradVisitor<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if param.is_require_grad() {
            self.out
                .push(param.val().grad_remove(self.grads).map(crate::to_vec));
        }
    }
}

/// The gradients of the trainable parameters (None where the loss did not reach one), in the
/// order of [`trainable_values`].
pub fn trainable_grads<M: Module>(module: &M, grads: &mut Gradients) -> Vec<Option<Vec<f32>>> {
    let mut v = TrainableGradVisitor {
        grads,
        out: Vec::new(),
    };
    module.visit(&mut v);
    v.out
}

struct SetTrainableMapper<'a> {
    values: &'a [Vec<f32>],
    index: usize,
}

impl ModuleMapper for SetTrainableMapper<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if !param.is_require_grad() {
            return param;
        }
        let values = &self.values[self.index];
        self.index += 1;
        param.map(|old| {
            let shape = old.dims();
            Tensor::<D>::from_data(TensorData::new(values.clone(), shape), &old.device())
                .require_grad()
        })
    }
}

/// Replace the trainable parameters' values (in the order of [`trainable_values`]); frozen
/// ones are left as they are.
pub fn set_trainable_values<M: Module>(module: M, values: &[Vec<f32>]) -> M {
    let mut m = SetTrainableMapper { values, index: 0 };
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
    let entries: Vec<(String, Vec<usize>)> = order
        .iter()
        .map(|t| (t.name.clone(), t.shape.clone()))
        .collect();
    let mut w = SafetensorsWriter::create(path, &entries, metadata)?;
    for t in &order {
        w.put(&t.name, t.values)?;
    }
    w.finish()
}

/// A safetensors file written tensor by tensor, so a model larger than the memory left
/// beside it can be saved: the header (every name and shape, in the order given) first, then
/// each tensor's f32 values in that order, into a temporary file that [`Self::finish`] flushes
/// to disk and renames into place. Dropped unfinished, the temporary file is removed and
/// `path` is untouched.
pub struct SafetensorsWriter {
    path: std::path::PathBuf,
    tmp: std::path::PathBuf,
    file: Option<std::io::BufWriter<std::fs::File>>,
    entries: Vec<(String, usize)>,
    next: usize,
}

impl SafetensorsWriter {
    /// Start `path` with these tensors (names, shapes) and string metadata.
    pub fn create(
        path: &Path,
        entries: &[(String, Vec<usize>)],
        metadata: &BTreeMap<String, String>,
    ) -> Result<Self, NnError> {
        use std::io::Write;
        let io = |e| NnError::Io {
            path: path.display().to_string(),
            source: e,
        };
        let mut header = serde_json::Map::new();
        if !metadata.is_empty() {
            let m: serde_json::Map<String, serde_json::Value> = metadata
                .iter()
                .map(|(k, v)| (k.clone(), serde_json::Value::String(v.clone())))
                .collect();
            header.insert("__metadata__".into(), serde_json::Value::Object(m));
        }
        let mut offset = 0usize;
        for (name, shape) in entries {
            if header.contains_key(name) {
                return Err(NnError::Format {
                    path: path.display().to_string(),
                    message: format!("tensor {name} is named twice"),
                });
            }
            let end = offset + 4 * shape.iter().product::<usize>();
            header.insert(
                name.clone(),
                serde_json::json!({"dtype": "F32", "shape": shape, "data_offsets": [offset, end]}),
            );
            offset = end;
        }
        // serde_json's Map is ordered by key (no preserve_order feature), so the header is stable.
        let mut head =
            serde_json::to_vec(&serde_json::Value::Object(header)).expect("header serialises");
        while !head.len().is_multiple_of(8) {
            head.push(b' ');
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let tmp = path.with_extension(format!(
            "{}.tmp{}",
            path.extension().and_then(|e| e.to_str()).unwrap_or(""),
            std::process::id()
        ));
        let mut file =
            std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&tmp).map_err(io)?);
        file.write_all(&(head.len() as u64).to_le_bytes())
            .and_then(|()| file.write_all(&head))
            .map_err(io)?;
        Ok(Self {
            path: path.to_path_buf(),
            tmp,
            file: Some(file),
            entries: entries
                .iter()
                .map(|(n, s)| (n.clone(), s.iter().product()))
                .collect(),
            next: 0,
        })
    }

    fn io(&self, e: std::io::Error) -> NnError {
        NnError::Io {
            path: self.path.display().to_string(),
            source: e,
        }
    }

    /// The values of the next tensor, which must be `name` with its shape's count.
    pub fn put(&mut self, name: &str, values: &[f32]) -> Result<(), NnError> {
        use std::io::Write;
        let format = |message: String| NnError::Format {
            path: self.path.display().to_string(),
            message,
        };
        let Some((want, n)) = self.entries.get(self.next) else {
            return Err(format(format!("tensor {name} is not in the header")));
        };
        if want != name || *n != values.len() {
            return Err(format(format!(
                "tensor {name} ({} values) given where the header has {want} ({n} values)",
                values.len()
            )));
        }
        self.next += 1;
        let file = self.file.as_mut().expect("open until finished");
        let mut buf = [0u8; 4096];
        for chunk in values.chunks(buf.len() / 4) {
            for (b, v) in buf.chunks_exact_mut(4).zip(chunk) {
                b.copy_from_slice(&v.to_le_bytes());
            }
            if let Err(e) = file.write_all(&buf[..4 * chunk.len()]) {
                return Err(self.io(e));
            }
        }
        Ok(())
    }

    /// Flush, sync and rename into place; every tensor of the header must have been put.
    pub fn finish(mut self) -> Result<(), NnError> {
        if let Some((name, _)) = self.entries.get(self.next) {
            return Err(NnError::Format {
                path: self.path.display().to_string(),
                message: format!("tensor {name} was never written"),
            });
        }
        let file = self.file.take().expect("open until finished");
        let done = file
            .into_inner()
            .map_err(|e| e.into_error())
            .and_then(|f| f.sync_all())
            .and_then(|()| std::fs::rename(&self.tmp, &self.path));
        done.map_err(|e| self.io(e))
    }
}

impl Drop for SafetensorsWriter {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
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
        let (values, dtype) = decode(view.dtype(), view.data(), &p, &name)?;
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

/// A stored tensor's bytes as f32 values, and the dtype's name (F32, BF16 and F16; others are
/// refused naming the tensor).
fn decode(
    dtype: Dtype,
    data: &[u8],
    path: &str,
    name: &str,
) -> Result<(Vec<f32>, &'static str), NnError> {
    Ok(match dtype {
        Dtype::F32 => (
            data.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            "F32",
        ),
        // bf16 is f32's upper half: exact.
        Dtype::BF16 => (
            data.chunks_exact(2)
                .map(|c| f32::from_bits((u16::from_le_bytes([c[0], c[1]]) as u32) << 16))
                .collect(),
            "BF16",
        ),
        Dtype::F16 => (
            data.chunks_exact(2)
                .map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            "F16",
        ),
        other => {
            return Err(NnError::Dtype {
                path: path.to_string(),
                name: name.to_string(),
                dtype: format!("{other:?}"),
            });
        }
    })
}

/// The tensors of a safetensors file whose names `keep` accepts, read by seeking to each
/// (the rest of the file is never read): a few tensors out of a checkpoint of many gigabytes.
pub fn read_safetensors_named(
    path: &Path,
    keep: &dyn Fn(&str) -> bool,
) -> Result<Tensors, NnError> {
    let mut lazy = LazySafetensors::open(path)?;
    let names: Vec<String> = lazy.names().filter(|n| keep(n)).cloned().collect();
    let mut out = BTreeMap::new();
    for name in names {
        if let Some(t) = lazy.take(&name)? {
            out.insert(name, t);
        }
    }
    Ok(out)
}

/// Where one tensor lies in a safetensors file.
#[derive(Debug, Clone)]
struct LazyEntry {
    shape: Vec<usize>,
    dtype: Dtype,
    /// Byte range from the start of the data section.
    start: u64,
    end: u64,
}

/// A safetensors file read tensor by tensor: the header at [`Self::open`], each tensor's bytes
/// only when it is taken, so a model is built from a checkpoint of many gigabytes with one
/// tensor in memory beside it (not the whole file, and not the whole file decoded).
#[derive(Debug)]
pub struct LazySafetensors {
    path: String,
    file: std::fs::File,
    data_start: u64,
    entries: BTreeMap<String, LazyEntry>,
}

impl LazySafetensors {
    /// Read the header of `path` and check every entry against the file's size.
    pub fn open(path: &Path) -> Result<Self, NnError> {
        use std::io::Read;
        let p = path.display().to_string();
        let io = |e| NnError::Io {
            path: p.clone(),
            source: e,
        };
        let format = |message: String| NnError::Format {
            path: p.clone(),
            message,
        };
        let mut file = std::fs::File::open(path).map_err(io)?;
        let total = file.metadata().map_err(io)?.len();
        let mut len = [0u8; 8];
        file.read_exact(&mut len)
            .map_err(|e| format(format!("no safetensors header: {e}")))?;
        let n = u64::from_le_bytes(len);
        if n > total.saturating_sub(8) || n > 100 << 20 {
            return Err(format(format!("header of {n} bytes in a file of {total}")));
        }
        let mut head = vec![0u8; n as usize];
        file.read_exact(&mut head).map_err(io)?;
        let header: serde_json::Map<String, serde_json::Value> =
            serde_json::from_slice(&head).map_err(|e| format(format!("header: {e}")))?;
        let data = total - 8 - n;
        let mut entries = BTreeMap::new();
        for (name, entry) in header.iter().filter(|(k, _)| *k != "__metadata__") {
            let bad = || format(format!("tensor {name}: malformed header entry {entry}"));
            let dtype: Dtype = serde_json::from_value(entry["dtype"].clone()).map_err(|_| bad())?;
            let shape: Vec<usize> =
                serde_json::from_value(entry["shape"].clone()).map_err(|_| bad())?;
            let [start, end]: [u64; 2] =
                serde_json::from_value(entry["data_offsets"].clone()).map_err(|_| bad())?;
            let elems = shape
                .iter()
                .try_fold(1u64, |a, &d| a.checked_mul(d as u64))
                .ok_or_else(bad)?;
            let width: u64 = match dtype {
                Dtype::F32 => 4,
                Dtype::BF16 | Dtype::F16 => 2,
                other => {
                    return Err(NnError::Dtype {
                        path: p.clone(),
                        name: name.clone(),
                        dtype: format!("{other:?}"),
                    });
                }
            };
            if end < start || Some(end - start) != elems.checked_mul(width) || end > data {
                return Err(bad());
            }
            entries.insert(
                name.clone(),
                LazyEntry {
                    shape,
                    dtype,
                    start,
                    end,
                },
            );
        }
        Ok(Self {
            path: p,
            file,
            data_start: 8 + n,
            entries,
        })
    }

    /// The names of the tensors not yet taken, sorted.
    pub fn names(&self) -> impl Iterator<Item = &String> {
        self.entries.keys()
    }

    /// Whether tensor `name` is there (and not yet taken).
    pub fn contains(&self, name: &str) -> bool {
        self.entries.contains_key(name)
    }

    /// Tensor `name`'s shape.
    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.entries.get(name).map(|e| e.shape.as_slice())
    }

    /// The stored dtypes (`F32`, `BF16`, `F16`) of the tensors not yet taken.
    pub fn dtypes(&self) -> std::collections::BTreeSet<&'static str> {
        self.entries
            .values()
            .map(|e| match e.dtype {
                Dtype::BF16 => "BF16",
                Dtype::F16 => "F16",
                _ => "F32",
            })
            .collect()
    }

    /// Call tensor `from` `to` from now on (false when there is no `from`, or a `to` already).
    pub fn rename(&mut self, from: &str, to: String) -> bool {
        if self.entries.contains_key(&to) {
            return false;
        }
        match self.entries.remove(from) {
            Some(e) => {
                self.entries.insert(to, e);
                true
            }
            None => false,
        }
    }

    /// Forget tensor `name` without reading it; whether it was there.
    pub fn remove(&mut self, name: &str) -> bool {
        self.entries.remove(name).is_some()
    }

    /// Read and decode tensor `name` (none when it is not there); it is then no longer listed.
    pub fn take(&mut self, name: &str) -> Result<Option<TensorIn>, NnError> {
        use std::io::{Read, Seek, SeekFrom};
        let Some(e) = self.entries.remove(name) else {
            return Ok(None);
        };
        let io = |err| NnError::Io {
            path: self.path.clone(),
            source: err,
        };
        let mut data = vec![0u8; (e.end - e.start) as usize];
        self.file
            .seek(SeekFrom::Start(self.data_start + e.start))
            .map_err(io)?;
        self.file.read_exact(&mut data).map_err(io)?;
        let (values, dtype) = decode(e.dtype, &data, &self.path, name)?;
        Ok(Some(TensorIn {
            shape: e.shape,
            values,
            dtype,
        }))
    }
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

    fn lazy_refused(bytes: &[u8]) -> String {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("crafted.safetensors");
        std::fs::write(&path, bytes).unwrap();
        match LazySafetensors::open(&path) {
            Ok(_) => panic!("a crafted file was opened"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn a_lazily_read_file_gives_what_the_whole_read_gives_and_refuses_crafted_headers() {
        let bf: [u16; 2] = [0x3f80, 0xc020];
        let mut data: Vec<u8> = [3.5f32, -1.0, 0.25]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        data.extend(bf.iter().flat_map(|h| h.to_le_bytes()));
        let h = r#"{"__metadata__":{"k":"v"},"a":{"dtype":"F32","shape":[3],"data_offsets":[0,12]},"model.b":{"dtype":"BF16","shape":[1,2],"data_offsets":[12,16]}}"#;
        let bytes = file(h, &data);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.safetensors");
        std::fs::write(&path, &bytes).unwrap();
        let (whole, _) = parse_safetensors(&bytes, "t").unwrap();
        let mut lazy = LazySafetensors::open(&path).unwrap();
        assert_eq!(lazy.names().collect::<Vec<_>>(), ["a", "model.b"]);
        assert_eq!(
            lazy.dtypes().into_iter().collect::<Vec<_>>(),
            ["BF16", "F32"]
        );
        assert_eq!(lazy.shape("model.b"), Some(&[1usize, 2][..]));
        assert!(lazy.rename("model.b", "b".into()));
        assert!(
            !lazy.rename("a", "b".into()),
            "no rename onto an existing name"
        );
        let b = lazy.take("b").unwrap().unwrap();
        assert_eq!(
            (b.values, b.shape),
            (whole["model.b"].values.clone(), vec![1, 2])
        );
        assert!(lazy.take("b").unwrap().is_none(), "a tensor is taken once");
        assert_eq!(lazy.take("a").unwrap().unwrap().values, whole["a"].values);
        assert_eq!(lazy.names().count(), 0);
        let named = read_safetensors_named(&path, &|n| n == "a").unwrap();
        assert_eq!(named.keys().collect::<Vec<_>>(), ["a"]);

        let good = file(
            r#"{"t":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#,
            &[0; 8],
        );
        for claim in [u64::MAX, good.len() as u64, 1 << 40] {
            let mut b = good.clone();
            b[..8].copy_from_slice(&claim.to_le_bytes());
            assert!(lazy_refused(&b).contains("crafted.safetensors"));
        }
        for shape in [
            "[4294967296,4294967296,16]",
            "[3]",
            "[18446744073709551615]",
        ] {
            let h = format!(r#"{{"t":{{"dtype":"F32","shape":{shape},"data_offsets":[0,8]}}}}"#);
            assert!(lazy_refused(&file(&h, &[0; 8])).contains("crafted.safetensors"));
        }
        for offsets in ["[0,16]", "[8,0]", "[0,18446744073709551615]"] {
            let h = format!(r#"{{"t":{{"dtype":"F32","shape":[2],"data_offsets":{offsets}}}}}"#);
            assert!(lazy_refused(&file(&h, &[0; 8])).contains("crafted.safetensors"));
        }
        assert!(lazy_refused(&file("{not json", &[])).contains("crafted.safetensors"));
        let h = r#"{"t":{"dtype":"F64","shape":[1],"data_offsets":[0,8]}}"#;
        assert!(lazy_refused(&file(h, &[0; 8])).contains("F64"));
    }

    #[test]
    fn the_streaming_writer_checks_its_order_and_leaves_nothing_half_written() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        let entries = vec![("x".to_string(), vec![2]), ("y".to_string(), vec![1, 3])];
        let meta = BTreeMap::from([("m".to_string(), "1".to_string())]);
        let mut w = SafetensorsWriter::create(&path, &entries, &meta).unwrap();
        assert!(w.put("y", &[1.0, 2.0, 3.0]).is_err(), "out of order");
        assert!(w.put("x", &[1.0]).is_err(), "wrong count");
        w.put("x", &[1.0, 2.0]).unwrap();
        assert!(w.finish().is_err(), "y was never written");
        assert!(!path.exists());
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "no temporary file left"
        );
        let mut w = SafetensorsWriter::create(&path, &entries, &meta).unwrap();
        w.put("x", &[1.0, 2.0]).unwrap();
        w.put("y", &[3.0, 4.0, 5.0]).unwrap();
        w.finish().unwrap();
        let (t, m) = read_safetensors(&path).unwrap();
        assert_eq!(t["y"].values, [3.0, 4.0, 5.0]);
        assert_eq!(
            (t["y"].shape.clone(), m["m"].clone()),
            (vec![1, 3], "1".to_string())
        );
        assert!(
            SafetensorsWriter::create(&path, &[entries[0].clone(), entries[0].clone()], &meta)
                .is_err(),
            "a name twice"
        );
    }
}
