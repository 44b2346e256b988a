//! Named tensors as the runtime keeps them: f32 data (whatever the stored float type) plus shape,
//! and the safetensors reading, validation, hashing and atomic writing shared by both file kinds.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use sha2::{Digest, Sha256};

use super::schema::TensorSpec;
use crate::error::{Error, Result};

/// How a float tensor is stored on disk (computation is always f32).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StorageType {
    /// 32-bit float.
    F32,
    /// IEEE half precision.
    F16,
    /// bfloat16.
    BF16,
}

impl StorageType {
    fn dtype(self) -> Dtype {
        match self {
            StorageType::F32 => Dtype::F32,
            StorageType::F16 => Dtype::F16,
            StorageType::BF16 => Dtype::BF16,
        }
    }
}

/// The data of one tensor.
#[derive(Clone, Debug, PartialEq)]
pub enum WeightData {
    /// Float values, converted to f32 on load.
    Float {
        /// The values, row-major.
        values: Vec<f32>,
        /// How they are stored in the file.
        storage: StorageType,
    },
    /// A 64-bit integer tensor (running-statistics counts).
    I64(Vec<i64>),
}

/// One named tensor.
#[derive(Clone, Debug, PartialEq)]
pub struct Weight {
    /// Shape; `[]` for a scalar.
    pub shape: Vec<usize>,
    /// Values.
    pub data: WeightData,
}

impl Weight {
    /// An f32 tensor.
    pub fn f32(shape: Vec<usize>, values: Vec<f32>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len());
        Weight {
            shape,
            data: WeightData::Float {
                values,
                storage: StorageType::F32,
            },
        }
    }

    /// An i64 scalar (a running-statistics count).
    pub fn count(n: i64) -> Self {
        Weight {
            shape: vec![],
            data: WeightData::I64(vec![n]),
        }
    }

    /// The float values, or `None` for an integer tensor.
    pub fn values(&self) -> Option<&[f32]> {
        match &self.data {
            WeightData::Float { values, .. } => Some(values),
            WeightData::I64(_) => None,
        }
    }

    /// Raw little-endian bytes as stored with the tensor's storage type.
    fn stored_bytes(&self) -> (Dtype, Vec<u8>) {
        match &self.data {
            WeightData::Float { values, storage } => {
                let bytes = match storage {
                    StorageType::F32 => values.iter().flat_map(|v| v.to_le_bytes()).collect(),
                    StorageType::F16 => values
                        .iter()
                        .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                        .collect(),
                    StorageType::BF16 => values
                        .iter()
                        .flat_map(|v| half::bf16::from_f32(*v).to_le_bytes())
                        .collect(),
                };
                (storage.dtype(), bytes)
            }
            WeightData::I64(v) => (Dtype::I64, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        }
    }
}

/// A set of named tensors.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Weights {
    tensors: BTreeMap<String, Weight>,
}

impl Weights {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Inserts or replaces a tensor.
    pub fn insert(&mut self, name: impl Into<String>, w: Weight) {
        self.tensors.insert(name.into(), w);
    }

    /// The tensor called `name`.
    pub fn get(&self, name: &str) -> Option<&Weight> {
        self.tensors.get(name)
    }

    /// The float values of `name`, or an error naming the tensor.
    pub fn values(&self, name: &str) -> Result<&[f32]> {
        self.get(name)
            .ok_or_else(|| Error::tensor(name, "missing"))?
            .values()
            .ok_or_else(|| Error::tensor(name, "is not a float tensor"))
    }

    /// Names and tensors in sorted order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Weight)> {
        self.tensors.iter().map(|(k, v)| (k.as_str(), v))
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// Whether there are no tensors.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Number of float parameters.
    pub fn num_parameters(&self) -> usize {
        self.tensors
            .values()
            .filter_map(|w| w.values())
            .map(|v| v.len())
            .sum()
    }

    /// Changes the storage type of every float tensor (values are rounded to it).
    pub fn set_storage(&mut self, storage: StorageType) {
        for w in self.tensors.values_mut() {
            if let WeightData::Float { values, storage: s } = &mut w.data {
                *s = storage;
                for v in values.iter_mut() {
                    *v = match storage {
                        StorageType::F32 => *v,
                        StorageType::F16 => half::f16::from_f32(*v).to_f32(),
                        StorageType::BF16 => half::bf16::from_f32(*v).to_f32(),
                    };
                }
            }
        }
    }

    /// Checks that exactly the expected tensors are present, with their dtype kind and shape,
    /// and that every float value is finite.
    pub(crate) fn validate(&self, expected: &[TensorSpec]) -> Result<()> {
        for e in expected {
            let w = self.get(&e.name).ok_or_else(|| {
                Error::tensor(&e.name, format!("missing (expected shape {:?})", e.shape))
            })?;
            match (&w.data, e.is_float()) {
                (WeightData::Float { values, .. }, true) => {
                    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                        return Err(Error::tensor(
                            &e.name,
                            format!("holds a non-finite value ({}) at flat index {i}", values[i]),
                        ));
                    }
                }
                (WeightData::I64(_), false) => {}
                (WeightData::I64(_), true) => {
                    return Err(Error::tensor(
                        &e.name,
                        "expected a float tensor (F32, F16 or BF16), found I64",
                    ))
                }
                (WeightData::Float { storage, .. }, false) => {
                    return Err(Error::tensor(
                        &e.name,
                        format!("expected an I64 count, found {storage:?}"),
                    ))
                }
            }
            if w.shape != e.shape {
                return Err(Error::tensor(
                    &e.name,
                    format!("expected shape {:?}, found {:?}", e.shape, w.shape),
                ));
            }
        }
        if let Some((name, _)) = self
            .tensors
            .iter()
            .find(|(n, _)| !expected.iter().any(|e| &e.name == *n))
        {
            return Err(Error::tensor(name, "is not part of this configuration"));
        }
        Ok(())
    }

    /// SHA-256 over a domain tag, `header` and every tensor in sorted name order (see FORMAT.md).
    pub(crate) fn content_hash(&self, domain: &str, header: &[u8]) -> String {
        let mut h = Sha256::new();
        h.update(domain.as_bytes());
        h.update([0u8]);
        h.update(header);
        for (name, w) in &self.tensors {
            let (dtype, bytes) = w.stored_bytes();
            h.update(name.as_bytes());
            h.update([0u8]);
            h.update(format!("{dtype:?}").as_bytes());
            h.update([0u8]);
            for d in &w.shape {
                h.update((*d as u64).to_le_bytes());
            }
            h.update(&bytes);
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// Metadata key naming the file kind.
pub const META_FORMAT: &str = "tasktokens.format";
/// Metadata key holding the format version.
pub const META_VERSION: &str = "tasktokens.version";
/// Metadata key holding the JSON configuration.
pub const META_CONFIG: &str = "tasktokens.config";
/// The only format version this runtime reads and writes.
pub const FORMAT_VERSION: &str = "1";

/// Parses safetensors bytes into metadata and weights (any names, no validation against a config).
pub fn read_safetensors(bytes: &[u8]) -> Result<(HashMap<String, String>, Weights)> {
    let (_, meta) =
        SafeTensors::read_metadata(bytes).map_err(|e| Error::Safetensors(e.to_string()))?;
    // Collected, not cloned: without safetensors' `std` feature its map is hashbrown's.
    let metadata = meta
        .metadata()
        .iter()
        .flatten()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let st = SafeTensors::deserialize(bytes).map_err(|e| Error::Safetensors(e.to_string()))?;
    let mut weights = Weights::new();
    for (name, view) in st.iter() {
        weights.insert(name, weight_from_view(name, &view)?);
    }
    Ok((metadata, weights))
}

fn weight_from_view(name: &str, view: &TensorView<'_>) -> Result<Weight> {
    let shape = view.shape().to_vec();
    let raw = view.data();
    let data = match view.dtype() {
        Dtype::F32 => WeightData::Float {
            values: raw
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            storage: StorageType::F32,
        },
        Dtype::F16 => WeightData::Float {
            values: raw
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            storage: StorageType::F16,
        },
        Dtype::BF16 => WeightData::Float {
            values: raw
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            storage: StorageType::BF16,
        },
        Dtype::I64 => WeightData::I64(
            raw.chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("chunk of 8")))
                .collect(),
        ),
        other => {
            return Err(Error::tensor(
                name,
                format!("unsupported dtype {other:?} (expected F32, F16, BF16 or I64)"),
            ))
        }
    };
    Ok(Weight { shape, data })
}

/// Reads a whole file, naming it in the error.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| Error::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Reads this project's metadata: checks kind and version, returns the configuration JSON.
pub(crate) fn check_metadata<'m>(
    metadata: &'m HashMap<String, String>,
    kind: &str,
) -> Result<&'m str> {
    let found = metadata.get(META_FORMAT).ok_or_else(|| {
        Error::metadata(format!(
            "no `{META_FORMAT}` key: not a tasktokens file (a raw checkpoint must be converted first)"
        ))
    })?;
    if found != kind {
        return Err(Error::metadata(format!(
            "this is a `{found}` file, expected `{kind}`"
        )));
    }
    match metadata.get(META_VERSION) {
        Some(v) if v == FORMAT_VERSION => {}
        Some(v) => {
            return Err(Error::metadata(format!(
            "format version {v:?} is not supported (this runtime reads version {FORMAT_VERSION})"
        )))
        }
        None => return Err(Error::metadata(format!("no `{META_VERSION}` key"))),
    }
    metadata
        .get(META_CONFIG)
        .map(String::as_str)
        .ok_or_else(|| Error::metadata(format!("no `{META_CONFIG}` key")))
}

/// Serialises weights and metadata into safetensors bytes.
pub(crate) fn to_safetensors(
    weights: &Weights,
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>> {
    let stored: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = weights
        .iter()
        .map(|(n, w)| {
            let (dtype, bytes) = w.stored_bytes();
            (n.to_string(), dtype, w.shape.clone(), bytes)
        })
        .collect();
    let views = stored
        .iter()
        .map(|(n, d, s, b)| {
            TensorView::new(*d, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| Error::tensor(n, e.to_string()))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize(views, Some(metadata.into_iter().collect()))
        .map_err(|e| Error::Safetensors(e.to_string()))
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so that a
/// crash never leaves a half-written file under the final name.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let io = |source| Error::Io {
        path: path.display().to_string(),
        source,
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let file_name = path
        .file_name()
        .ok_or_else(|| Error::argument("path", format!("{} has no file name", path.display())))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        file_name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}
