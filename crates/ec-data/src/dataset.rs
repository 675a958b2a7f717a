//! The on-disk episode dataset: safetensors shards plus a versioned JSON index.
//!
//! # Layout
//!
//! ```text
//! DIR/dataset.json               metadata: format, version, episodes, groups, shards, checksums;
//!                                written last and atomically (without it: incomplete dataset)
//! DIR/<group>-00000.safetensors  shard files of one *group* of fields ("core", "particles", ...)
//! DIR/<group>-00001.safetensors
//! ```
//!
//! A **group** is a set of fields written together. The dataset is created with the group
//! [`CORE_GROUP`]; more groups can be added later with [`Dataset::add_group`] (for example an
//! encoder adding per-step `particles`) without touching the existing shards.
//!
//! Every group uses the same **episode partition**: shard `i` of every group holds the episodes
//! `i * episodes_per_shard .. min((i + 1) * episodes_per_shard, num_episodes)`.
//!
//! Inside a shard every field is one tensor named after the field:
//! - per-step fields have shape `[n, max_len, ...item_shape]`; the steps after the episode's
//!   length are zero padding;
//! - per-episode fields have shape `[n, ...item_shape]`;
//!
//! where `n` is the number of episodes in the shard. Data is little-endian, row-major. The shard
//! header's `__metadata__` repeats the format, group and episode range for self-description.
//!
//! # Integrity
//!
//! Every file is written through [`crate::atomic`] (temp file + fsync + rename), so a crash never
//! leaves a torn file, and `dataset.json` is written after all shards of a change. `dataset.json`
//! records each shard's size and XXH3-64 checksum; [`Dataset::open`] checks sizes, checksums,
//! safetensors headers and every tensor's dtype and shape against the field specs.
//! [`Dataset::open_unverified`] skips only the checksum pass (which reads every byte).
//!
//! # Reading
//!
//! Shards are memory-mapped; reads copy only the requested episode/steps out of the map, so a
//! dataset of tens of GB can be sampled with little memory. Shard files are never modified in
//! place by this module (replacements are new files renamed over or next to the old ones), so
//! an open [`Dataset`] keeps seeing consistent data even while a group is being added.
//! Modifying or truncating shard files by other means while they are mapped is not supported.
//!
//! # Versioning
//!
//! `dataset.json` carries [`FORMAT_NAME`] and [`FORMAT_VERSION`]. A file with a newer version is
//! refused with a clear error; unknown extra keys in `dataset.json` are ignored (use `extra` for
//! free-form additions).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;
use std::fs;
use std::io::{self, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use safetensors::tensor::{Metadata as HeaderMetadata, TensorInfo};
use safetensors::{Dtype, SafeTensorError, SafeTensors};
use serde::{Deserialize, Serialize};
use xxhash_rust::xxh3::{Xxh3Default, xxh3_64};

use crate::atomic::{write_atomic, write_atomic_with};

/// The `format` string of `dataset.json`.
pub const FORMAT_NAME: &str = "ec-episodes";
/// The newest format version this build reads and the version it writes.
pub const FORMAT_VERSION: u32 = 1;
/// The metadata file name inside a dataset directory.
pub const META_FILE: &str = "dataset.json";
/// The group created by [`DatasetWriter`].
pub const CORE_GROUP: &str = "core";
/// File extension of shard files.
const SHARD_EXT: &str = ".safetensors";
/// Size of the little-endian header-length prefix of a safetensors file.
const HEADER_LEN_BYTES: usize = 8;

/// Result type of this module.
pub type Result<T> = std::result::Result<T, DatasetError>;

/// Errors of writing, opening and reading datasets.
///
/// Every message starts with the file or directory concerned and names the field (if any) and
/// what was expected.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// An I/O operation on `path` failed.
    #[error("{}: {error}", path.display())]
    Io { path: PathBuf, error: io::Error },
    /// The directory has no `dataset.json`: the writer never finished (or it is not a dataset).
    #[error(
        "{}: incomplete dataset: {META_FILE} is missing (the writer did not finish, or this is not a dataset directory)",
        dir.display()
    )]
    Incomplete { dir: PathBuf },
    /// The directory already holds a dataset (or the shards of an unfinished one).
    #[error("{}: {msg}", path.display())]
    Exists { path: PathBuf, msg: String },
    /// `dataset.json` names another format.
    #[error("{}: unknown format {found:?}, expected {FORMAT_NAME:?}", path.display())]
    UnknownFormat { path: PathBuf, found: String },
    /// `dataset.json` has a newer version than this build.
    #[error(
        "{}: format version {found} is newer than this build understands ({FORMAT_VERSION})",
        path.display()
    )]
    UnsupportedVersion { path: PathBuf, found: u64 },
    /// A shard is shorter than recorded in `dataset.json`.
    #[error("{}: truncated: {on_disk} bytes on disk, {META_FILE} records {recorded}", path.display())]
    Truncated { path: PathBuf, on_disk: u64, recorded: u64 },
    /// A shard is longer than recorded in `dataset.json`.
    #[error("{}: size mismatch: {on_disk} bytes on disk, {META_FILE} records {recorded}", path.display())]
    SizeMismatch { path: PathBuf, on_disk: u64, recorded: u64 },
    /// A shard's XXH3 checksum differs from `dataset.json` (`path` is the `dataset.json`).
    #[error("{}: checksum mismatch for {file} (file corrupted)", path.display())]
    ChecksumMismatch { path: PathBuf, file: String },
    /// A shard is not a valid safetensors file.
    #[error("{}: invalid safetensors data: {error}", path.display())]
    Safetensors { path: PathBuf, error: SafeTensorError },
    /// A field is missing, unknown, or has the wrong dtype, shape or length.
    #[error("{}: field '{field}' {msg}", path.display())]
    Field { path: PathBuf, field: String, msg: String },
    /// Any other inconsistency in a file or a request.
    #[error("{}: {msg}", path.display())]
    Invalid { path: PathBuf, msg: String },
    /// The `fill` callback of [`Dataset::add_group`] failed.
    #[error("{}: filling group '{group}', episode {episode}: {error}", path.display())]
    Fill { path: PathBuf, group: String, episode: usize, error: Box<DatasetError> },
    /// An error from outside this module (e.g. an encoder inside an `add_group` callback).
    #[error(transparent)]
    External(Box<dyn std::error::Error + Send + Sync>),
}

impl DatasetError {
    /// Wraps a foreign error, e.g. to return it from an [`Dataset::add_group`] callback.
    pub fn external(error: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> Self {
        Self::External(error.into())
    }

    fn io(path: &Path) -> impl FnOnce(io::Error) -> Self + '_ {
        move |error| Self::Io { path: path.to_path_buf(), error }
    }

    fn invalid(path: &Path, msg: impl Into<String>) -> Self {
        Self::Invalid { path: path.to_path_buf(), msg: msg.into() }
    }

    fn field(path: &Path, field: &str, msg: impl Into<String>) -> Self {
        Self::Field { path: path.to_path_buf(), field: field.to_string(), msg: msg.into() }
    }
}

// ---------------------------------------------------------------------------------------------
// Field specifications and data
// ---------------------------------------------------------------------------------------------

/// Element type of a field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    /// 32-bit float, little-endian.
    F32,
    /// Unsigned byte (images).
    U8,
}

impl DType {
    /// Size of one element in bytes.
    pub fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::U8 => 1,
        }
    }

    /// The corresponding safetensors dtype.
    fn safetensors(self) -> Dtype {
        match self {
            DType::F32 => Dtype::F32,
            DType::U8 => Dtype::U8,
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DType::F32 => "f32",
            DType::U8 => "u8",
        })
    }
}

/// Describes one field of a dataset.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FieldSpec {
    /// Field (= tensor) name, unique across all groups of a dataset.
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// `true`: one item per step (tensor `[n, max_len, ...shape]`); `false`: one item per
    /// episode (tensor `[n, ...shape]`).
    pub per_step: bool,
    /// Shape of one item (empty for a scalar).
    pub shape: Vec<usize>,
}

impl FieldSpec {
    /// A per-step `f32` field with items of `shape`.
    pub fn step_f32(name: impl Into<String>, shape: impl Into<Vec<usize>>) -> Self {
        Self { name: name.into(), dtype: DType::F32, per_step: true, shape: shape.into() }
    }

    /// A per-episode `f32` field with one item of `shape`.
    pub fn episode_f32(name: impl Into<String>, shape: impl Into<Vec<usize>>) -> Self {
        Self { name: name.into(), dtype: DType::F32, per_step: false, shape: shape.into() }
    }

    /// A per-step `u8` field with items of `shape` (e.g. `[views, 3, H, W]` images).
    pub fn step_u8(name: impl Into<String>, shape: impl Into<Vec<usize>>) -> Self {
        Self { name: name.into(), dtype: DType::U8, per_step: true, shape: shape.into() }
    }

    /// A per-episode `u8` field with one item of `shape`.
    pub fn episode_u8(name: impl Into<String>, shape: impl Into<Vec<usize>>) -> Self {
        Self { name: name.into(), dtype: DType::U8, per_step: false, shape: shape.into() }
    }

    /// Number of elements of one item (product of `shape`, 1 for a scalar).
    pub fn item_len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Number of elements this field has for an episode of `len` steps.
    pub fn episode_elems(&self, len: usize) -> usize {
        if self.per_step { len * self.item_len() } else { self.item_len() }
    }

    /// Shape of the tensor holding `n` episodes in a shard.
    pub fn tensor_shape(&self, n: usize, max_len: usize) -> Vec<usize> {
        let mut shape = vec![n];
        if self.per_step {
            shape.push(max_len);
        }
        shape.extend_from_slice(&self.shape);
        shape
    }

    /// Bytes of one item.
    fn item_bytes(&self) -> usize {
        self.item_len() * self.dtype.size()
    }

    /// Bytes one episode occupies in the shard tensor (including padding).
    fn episode_stride(&self, max_len: usize) -> usize {
        if self.per_step { max_len * self.item_bytes() } else { self.item_bytes() }
    }
}

/// The values of one field for one episode: flat, row-major. For a per-step field only the
/// episode's valid steps are given (`len * item_len` values, no padding).
#[derive(Debug, Clone, PartialEq)]
pub enum FieldData {
    F32(Vec<f32>),
    U8(Vec<u8>),
}

impl FieldData {
    /// Element type of the data.
    pub fn dtype(&self) -> DType {
        match self {
            FieldData::F32(_) => DType::F32,
            FieldData::U8(_) => DType::U8,
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            FieldData::F32(v) => v.len(),
            FieldData::U8(v) => v.len(),
        }
    }

    /// Whether there are no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values if this is `f32` data.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match self {
            FieldData::F32(v) => Some(v),
            FieldData::U8(_) => None,
        }
    }

    /// The values if this is `u8` data.
    pub fn as_u8(&self) -> Option<&[u8]> {
        match self {
            FieldData::U8(v) => Some(v),
            FieldData::F32(_) => None,
        }
    }
}

impl From<Vec<f32>> for FieldData {
    fn from(v: Vec<f32>) -> Self {
        FieldData::F32(v)
    }
}

impl From<Vec<u8>> for FieldData {
    fn from(v: Vec<u8>) -> Self {
        FieldData::U8(v)
    }
}

/// One episode handed to [`DatasetWriter::push`].
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// Environment seed of the episode.
    pub seed: u64,
    /// Number of valid steps (`1..=max_len`).
    pub len: usize,
    /// Whether the episode reached its goal.
    pub success: bool,
    /// One entry per field of the spec, in any order.
    pub fields: Vec<(String, FieldData)>,
}

impl EpisodeRecord {
    /// An episode without fields; add them with [`EpisodeRecord::with`].
    pub fn new(seed: u64, len: usize, success: bool) -> Self {
        Self { seed, len, success, fields: Vec::new() }
    }

    /// Adds a field (builder style).
    pub fn with(mut self, name: impl Into<String>, data: impl Into<FieldData>) -> Self {
        self.fields.push((name.into(), data.into()));
        self
    }
}

/// What a new dataset holds; given to [`DatasetWriter::create`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DatasetSpec {
    /// Environment configuration (opaque to this module).
    pub env: serde_json::Value,
    /// Name of the policy that produced the episodes (e.g. `"expert"`).
    pub policy: String,
    /// Seed of the collection run.
    pub seed: u64,
    /// Maximum episode length; per-step tensors are padded to it.
    pub max_len: usize,
    /// Episodes per shard file (the last shard may hold fewer).
    pub episodes_per_shard: usize,
    /// Fields of the [`CORE_GROUP`].
    pub fields: Vec<FieldSpec>,
    /// Free-form additional metadata (opaque to this module).
    pub extra: serde_json::Value,
}

// ---------------------------------------------------------------------------------------------
// dataset.json
// ---------------------------------------------------------------------------------------------

/// Per-episode metadata in `dataset.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub seed: u64,
    pub len: usize,
    pub success: bool,
}

/// One shard file of a group.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardMeta {
    /// File name relative to the dataset directory.
    pub file: String,
    /// Index of the first episode in the shard.
    pub first_episode: usize,
    /// Number of episodes in the shard.
    pub num_episodes: usize,
    /// File size in bytes.
    pub bytes: u64,
    /// XXH3-64 of the whole file, 16 lowercase hex digits.
    pub xxh3: String,
}

/// A set of fields written together, with its shard files.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct GroupMeta {
    pub name: String,
    pub fields: Vec<FieldSpec>,
    pub shards: Vec<ShardMeta>,
}

/// The contents of `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    /// Always [`FORMAT_NAME`].
    pub format: String,
    /// Format version the file was written with.
    pub version: u32,
    /// Environment configuration given by the writer.
    pub env: serde_json::Value,
    /// Policy that produced the episodes.
    pub policy: String,
    /// Seed of the collection run.
    pub seed: u64,
    /// Maximum episode length (padded length of per-step tensors).
    pub max_len: usize,
    /// Episodes per shard (all groups share this partition).
    pub episodes_per_shard: usize,
    /// All episodes, in order.
    pub episodes: Vec<EpisodeMeta>,
    /// Field groups; the first is [`CORE_GROUP`].
    pub groups: Vec<GroupMeta>,
    /// Free-form additional metadata.
    #[serde(default)]
    pub extra: serde_json::Value,
}

impl DatasetMeta {
    /// Reads and validates `DIR/dataset.json` (does not look at the shards).
    pub fn read(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let path = dir.join(META_FILE);
        let bytes = match fs::read(&path) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == io::ErrorKind::NotFound && dir.is_dir() => {
                return Err(DatasetError::Incomplete { dir: dir.to_path_buf() });
            }
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                return Err(DatasetError::invalid(dir, "dataset directory does not exist"));
            }
            Err(e) => return Err(DatasetError::io(&path)(e)),
        };
        Self::parse(&path, &bytes)
    }

    /// Parses and validates `dataset.json` contents; `path` is used in error messages.
    pub fn parse(path: &Path, bytes: &[u8]) -> Result<Self> {
        // Check format and version before the schema: a newer version may have another schema.
        let value: serde_json::Value = serde_json::from_slice(bytes)
            .map_err(|e| DatasetError::invalid(path, format!("invalid JSON: {e}")))?;
        let format = value.get("format").ok_or_else(|| {
            DatasetError::invalid(
                path,
                format!("missing field `format` (expected {FORMAT_NAME:?})"),
            )
        })?;
        match format.as_str() {
            Some(FORMAT_NAME) => {}
            Some(other) => {
                return Err(DatasetError::UnknownFormat {
                    path: path.to_path_buf(),
                    found: other.to_string(),
                });
            }
            None => {
                return Err(DatasetError::UnknownFormat {
                    path: path.to_path_buf(),
                    found: format.to_string(),
                });
            }
        }
        let version = value
            .get("version")
            .ok_or_else(|| DatasetError::invalid(path, "missing field `version`"))?
            .as_u64()
            .ok_or_else(|| {
                DatasetError::invalid(path, "field `version` is not an unsigned integer")
            })?;
        if version > u64::from(FORMAT_VERSION) {
            return Err(DatasetError::UnsupportedVersion {
                path: path.to_path_buf(),
                found: version,
            });
        }
        // Parse the typed form from the bytes so that errors carry line and column.
        let meta: DatasetMeta = serde_json::from_slice(bytes)
            .map_err(|e| DatasetError::invalid(path, format!("invalid metadata: {e}")))?;
        meta.validate(path)?;
        Ok(meta)
    }

    /// Checks internal consistency; `path` (the `dataset.json`) is used in error messages.
    pub fn validate(&self, path: &Path) -> Result<()> {
        if self.format != FORMAT_NAME {
            return Err(DatasetError::UnknownFormat {
                path: path.to_path_buf(),
                found: self.format.clone(),
            });
        }
        if self.version == 0 {
            return Err(DatasetError::invalid(path, "format version 0 is not valid"));
        }
        if self.version > FORMAT_VERSION {
            return Err(DatasetError::UnsupportedVersion {
                path: path.to_path_buf(),
                found: u64::from(self.version),
            });
        }
        validate_layout(path, self.max_len, self.episodes_per_shard)?;
        for (i, ep) in self.episodes.iter().enumerate() {
            validate_episode_len(path, i, ep.seed, ep.len, self.max_len)?;
        }

        let mut group_names = HashSet::new();
        let mut field_groups: HashMap<&str, &str> = HashMap::new();
        let mut files = HashSet::new();
        for group in &self.groups {
            validate_group_name(path, &group.name)?;
            if !group_names.insert(group.name.as_str()) {
                return Err(DatasetError::invalid(
                    path,
                    format!("group '{}' is listed twice", group.name),
                ));
            }
            for field in &group.fields {
                validate_field_spec(path, field, self.episodes_per_shard, self.max_len)?;
                if let Some(other) = field_groups.insert(&field.name, &group.name) {
                    return Err(DatasetError::field(
                        path,
                        &field.name,
                        format!("is defined twice (groups '{other}' and '{}')", group.name),
                    ));
                }
            }
            self.validate_shards(path, group)?;
            for shard in &group.shards {
                if !files.insert(shard.file.as_str()) {
                    return Err(DatasetError::invalid(
                        path,
                        format!("shard file {} is listed twice", shard.file),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Checks that the shards of `group` follow the dataset's episode partition.
    fn validate_shards(&self, path: &Path, group: &GroupMeta) -> Result<()> {
        let n = self.episodes.len();
        let eps = self.episodes_per_shard;
        let mut covered = 0usize;
        for (i, shard) in group.shards.iter().enumerate() {
            let ctx = || format!("group '{}', shard {i} ({})", group.name, shard.file);
            if !is_plain_shard_name(&shard.file) {
                return Err(DatasetError::invalid(
                    path,
                    format!("{}: file name must be a plain *{SHARD_EXT} name", ctx()),
                ));
            }
            if shard.first_episode != covered {
                return Err(DatasetError::invalid(
                    path,
                    format!(
                        "{}: first_episode is {}, expected {covered}",
                        ctx(),
                        shard.first_episode
                    ),
                ));
            }
            let expected = eps.min(n.saturating_sub(covered));
            if expected == 0 {
                return Err(DatasetError::invalid(
                    path,
                    format!(
                        "{}: extra shard, the previous shards already cover all {n} episodes",
                        ctx()
                    ),
                ));
            }
            if shard.num_episodes != expected {
                return Err(DatasetError::invalid(
                    path,
                    format!(
                        "{}: num_episodes is {}, expected {expected} ({eps} per shard, {n} episodes)",
                        ctx(),
                        shard.num_episodes
                    ),
                ));
            }
            parse_xxh3(&shard.xxh3).ok_or_else(|| {
                DatasetError::invalid(
                    path,
                    format!("{}: xxh3 {:?} is not 16 hex digits", ctx(), shard.xxh3),
                )
            })?;
            covered += shard.num_episodes;
        }
        if covered != n {
            return Err(DatasetError::invalid(
                path,
                format!(
                    "group '{}': shards cover episodes 0..{covered}, but {n} episodes are listed",
                    group.name
                ),
            ));
        }
        Ok(())
    }

    /// Number of episodes.
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// The group and spec of a field.
    pub fn field(&self, name: &str) -> Option<(&GroupMeta, &FieldSpec)> {
        self.groups.iter().find_map(|g| g.fields.iter().find(|f| f.name == name).map(|f| (g, f)))
    }

    /// The group with this name.
    pub fn group(&self, name: &str) -> Option<&GroupMeta> {
        self.groups.iter().find(|g| g.name == name)
    }

    /// Number of shards of every group.
    pub fn num_shards(&self) -> usize {
        self.episodes.len().div_ceil(self.episodes_per_shard.max(1))
    }

    fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join(META_FILE);
        self.validate(&path)?;
        let mut bytes = serde_json::to_vec_pretty(self)
            .map_err(|e| DatasetError::invalid(&path, format!("cannot serialize metadata: {e}")))?;
        bytes.push(b'\n');
        write_atomic(&path, &bytes).map_err(DatasetError::io(&path))
    }
}

fn validate_layout(path: &Path, max_len: usize, episodes_per_shard: usize) -> Result<()> {
    if max_len == 0 {
        return Err(DatasetError::invalid(path, "max_len must be at least 1"));
    }
    if episodes_per_shard == 0 {
        return Err(DatasetError::invalid(path, "episodes_per_shard must be at least 1"));
    }
    Ok(())
}

fn validate_episode_len(
    path: &Path,
    ep: usize,
    seed: u64,
    len: usize,
    max_len: usize,
) -> Result<()> {
    if len == 0 {
        return Err(DatasetError::invalid(
            path,
            format!("episode {ep} (seed {seed}): len is 0, expected 1..={max_len}"),
        ));
    }
    if len > max_len {
        return Err(DatasetError::invalid(
            path,
            format!("episode {ep} (seed {seed}): len {len} exceeds max_len {max_len}"),
        ));
    }
    Ok(())
}

/// Group names become file-name prefixes: ASCII letters, digits, `_` and `-` only.
fn validate_group_name(path: &Path, name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(DatasetError::invalid(
            path,
            format!("invalid group name {name:?} (use 1-64 ASCII letters, digits, '_' or '-')"),
        ))
    }
}

/// Field names are tensor names: non-empty, printable, not the reserved `__metadata__` prefix.
fn validate_field_spec(
    path: &Path,
    field: &FieldSpec,
    episodes_per_shard: usize,
    max_len: usize,
) -> Result<()> {
    if field.name.is_empty()
        || field.name.starts_with("__")
        || field.name.chars().any(char::is_control)
    {
        return Err(DatasetError::field(
            path,
            &field.name,
            "is not a valid field name (must be non-empty, printable, not start with \"__\")",
        ));
    }
    // A full shard tensor must be addressable without overflow.
    let bytes = field
        .tensor_shape(episodes_per_shard, max_len)
        .iter()
        .try_fold(field.dtype.size(), |acc, &d| acc.checked_mul(d));
    if bytes.is_none() {
        return Err(DatasetError::field(
            path,
            &field.name,
            format!("shape {:?} is too large", field.shape),
        ));
    }
    Ok(())
}

fn validate_fields(
    path: &Path,
    fields: &[FieldSpec],
    episodes_per_shard: usize,
    max_len: usize,
) -> Result<()> {
    let mut names = HashSet::new();
    for field in fields {
        validate_field_spec(path, field, episodes_per_shard, max_len)?;
        if !names.insert(field.name.as_str()) {
            return Err(DatasetError::field(path, &field.name, "is defined twice"));
        }
    }
    Ok(())
}

fn is_plain_shard_name(file: &str) -> bool {
    file.len() > SHARD_EXT.len()
        && file.ends_with(SHARD_EXT)
        && !file.starts_with('.')
        && !file.contains(['/', '\\'])
        && Path::new(file).file_name().is_some_and(|n| n == file)
}

/// Whether `file` looks like a shard written by this module (`<group>[.vN]-<digits>.safetensors`).
fn looks_like_shard_file(file: &str) -> bool {
    let Some(stem) = file.strip_suffix(SHARD_EXT) else { return false };
    let Some((prefix, index)) = stem.rsplit_once('-') else { return false };
    !prefix.is_empty() && index.len() >= 5 && index.bytes().all(|b| b.is_ascii_digit())
}

/// Shard file name for generation `generation` of a group (generation > 0 after replacements).
fn shard_file_name(group: &str, generation: usize, index: usize) -> String {
    if generation == 0 {
        format!("{group}-{index:05}{SHARD_EXT}")
    } else {
        format!("{group}.v{generation}-{index:05}{SHARD_EXT}")
    }
}

fn format_xxh3(hash: u64) -> String {
    format!("{hash:016x}")
}

fn parse_xxh3(s: &str) -> Option<u64> {
    if s.len() == 16 && s.bytes().all(|b| b.is_ascii_hexdigit()) {
        u64::from_str_radix(s, 16).ok()
    } else {
        None
    }
}

// ---------------------------------------------------------------------------------------------
// Writing shards
// ---------------------------------------------------------------------------------------------

/// Checks one episode's fields against `specs` and returns them in spec order.
fn order_fields(
    path: &Path,
    specs: &[FieldSpec],
    episode: usize,
    len: usize,
    fields: Vec<(String, FieldData)>,
) -> Result<Vec<FieldData>> {
    let mut slots: Vec<Option<FieldData>> = vec![None; specs.len()];
    for (name, data) in fields {
        let Some(i) = specs.iter().position(|s| s.name == name) else {
            let known: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
            return Err(DatasetError::field(
                path,
                &name,
                format!(
                    "is not in the spec (episode {episode}; expected fields: {})",
                    known.join(", ")
                ),
            ));
        };
        let spec = &specs[i];
        if data.dtype() != spec.dtype {
            return Err(DatasetError::field(
                path,
                &name,
                format!("has {} data, expected {} (episode {episode})", data.dtype(), spec.dtype),
            ));
        }
        let expected = spec.episode_elems(len);
        if data.len() != expected {
            let how = if spec.per_step {
                format!("len {len} x item shape {:?}", spec.shape)
            } else {
                format!("per-episode item shape {:?}", spec.shape)
            };
            return Err(DatasetError::field(
                path,
                &name,
                format!(
                    "has {} values, expected {expected} = {how} (episode {episode})",
                    data.len()
                ),
            ));
        }
        if slots[i].replace(data).is_some() {
            return Err(DatasetError::field(
                path,
                &name,
                format!("is given twice (episode {episode})"),
            ));
        }
    }
    slots
        .into_iter()
        .zip(specs)
        .map(|(slot, spec)| {
            slot.ok_or_else(|| {
                DatasetError::field(path, &spec.name, format!("is missing (episode {episode})"))
            })
        })
        .collect()
}

/// A `Write` adapter that hashes and counts everything written through it.
struct HashingWriter<'a, W: Write> {
    inner: &'a mut W,
    hasher: Xxh3Default,
    bytes: u64,
}

impl<W: Write> Write for HashingWriter<'_, W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

fn write_f32s(w: &mut impl Write, values: &[f32]) -> io::Result<()> {
    let mut buf = [0u8; 16 * 1024];
    for chunk in values.chunks(buf.len() / 4) {
        for (dst, v) in buf.chunks_exact_mut(4).zip(chunk) {
            dst.copy_from_slice(&v.to_le_bytes());
        }
        w.write_all(&buf[..chunk.len() * 4])?;
    }
    Ok(())
}

fn write_zeros(w: &mut impl Write, mut n: usize) -> io::Result<()> {
    let buf = [0u8; 16 * 1024];
    while n > 0 {
        let k = n.min(buf.len());
        w.write_all(&buf[..k])?;
        n -= k;
    }
    Ok(())
}

/// A shard's safetensors header: `__metadata__` first, then the tensors in file order.
#[derive(Serialize)]
struct ShardHeader {
    #[serde(rename = "__metadata__")]
    info: BTreeMap<&'static str, String>,
    #[serde(flatten)]
    tensors: HeaderMetadata,
}

/// Writes one shard file atomically and returns its metadata.
///
/// The safetensors header is built with the safetensors crate's own `Metadata` (so it is exactly
/// what `SafeTensors::deserialize` expects); the tensor data is streamed from the unpadded
/// episode buffers, padding written on the fly, so no padded copy is ever materialised.
fn write_shard(
    dir: &Path,
    file: &str,
    group: &str,
    specs: &[FieldSpec],
    max_len: usize,
    first_episode: usize,
    episodes: &[(usize, Vec<FieldData>)],
) -> Result<ShardMeta> {
    let path = dir.join(file);
    let n = episodes.len();
    // Tensor order in the file: descending alignment, then spec order (keeps f32 data aligned).
    let mut order: Vec<usize> = (0..specs.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(specs[i].dtype.size()));

    let mut infos = Vec::with_capacity(specs.len());
    let mut offset = 0usize;
    for &i in &order {
        let spec = &specs[i];
        let len = n * spec.episode_stride(max_len);
        infos.push((
            spec.name.clone(),
            TensorInfo {
                dtype: spec.dtype.safetensors(),
                shape: spec.tensor_shape(n, max_len),
                data_offsets: (offset, offset + len),
            },
        ));
        offset += len;
    }
    let data_len = offset;
    // The shard's self-description goes in a sorted map of its own: the crate's `Metadata` keeps
    // it in a `HashMap`, whose order differs from process to process, and the same seed must
    // give the same bytes (and so the same checksums in `dataset.json`).
    let info = BTreeMap::from([
        ("format", FORMAT_NAME.to_string()),
        ("version", FORMAT_VERSION.to_string()),
        ("group", group.to_string()),
        ("first_episode", first_episode.to_string()),
        ("num_episodes", n.to_string()),
    ]);
    let tensors = HeaderMetadata::new(None, infos)
        .map_err(|error| DatasetError::Safetensors { path: path.clone(), error })?;
    let mut header = serde_json::to_string(&ShardHeader { info, tensors })
        .map_err(|e| DatasetError::invalid(&path, format!("cannot serialize shard header: {e}")))?
        .into_bytes();
    header.resize(header.len().next_multiple_of(HEADER_LEN_BYTES), b' ');
    let total = (HEADER_LEN_BYTES + header.len() + data_len) as u64;

    let mut digest = None;
    write_atomic_with(&path, |w| {
        let mut w = HashingWriter { inner: w, hasher: Xxh3Default::new(), bytes: 0 };
        w.write_all(&(header.len() as u64).to_le_bytes())?;
        w.write_all(&header)?;
        for &i in &order {
            let spec = &specs[i];
            for (len, fields) in episodes {
                match &fields[i] {
                    FieldData::F32(v) => write_f32s(&mut w, v)?,
                    FieldData::U8(v) => w.write_all(v)?,
                }
                if spec.per_step {
                    write_zeros(&mut w, (max_len - len) * spec.item_bytes())?;
                }
            }
        }
        w.flush()?;
        if w.bytes != total {
            return Err(io::Error::other(format!("wrote {} bytes, expected {total}", w.bytes)));
        }
        digest = Some(w.hasher.digest());
        Ok(())
    })
    .map_err(DatasetError::io(&path))?;
    let digest =
        digest.ok_or_else(|| DatasetError::invalid(&path, "shard written without a checksum"))?;

    Ok(ShardMeta {
        file: file.to_string(),
        first_episode,
        num_episodes: n,
        bytes: total,
        xxh3: format_xxh3(digest),
    })
}

/// Buffers the episodes of one shard of a group and writes shards as they fill up.
struct GroupWriter {
    dir: PathBuf,
    group: String,
    generation: usize,
    fields: Vec<FieldSpec>,
    max_len: usize,
    episodes_per_shard: usize,
    /// `(len, fields in spec order)` of the episodes of the shard being filled.
    buffer: Vec<(usize, Vec<FieldData>)>,
    /// Episodes already written to shards.
    flushed: usize,
    shards: Vec<ShardMeta>,
}

impl GroupWriter {
    fn push(&mut self, len: usize, fields: Vec<(String, FieldData)>) -> Result<()> {
        let episode = self.flushed + self.buffer.len();
        let fields = order_fields(&self.dir, &self.fields, episode, len, fields)?;
        self.buffer.push((len, fields));
        if self.buffer.len() == self.episodes_per_shard {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        if self.buffer.is_empty() {
            return Ok(());
        }
        let file = shard_file_name(&self.group, self.generation, self.shards.len());
        let shard = write_shard(
            &self.dir,
            &file,
            &self.group,
            &self.fields,
            self.max_len,
            self.flushed,
            &self.buffer,
        )?;
        self.flushed += self.buffer.len();
        self.buffer.clear();
        self.shards.push(shard);
        Ok(())
    }

    /// Best-effort removal of the shards written so far (after a failure).
    fn remove_written(&self) {
        for shard in &self.shards {
            let _ = fs::remove_file(self.dir.join(&shard.file));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// DatasetWriter
// ---------------------------------------------------------------------------------------------

/// Writes a new dataset: [`create`](Self::create), [`push`](Self::push) episodes,
/// [`finish`](Self::finish).
///
/// Memory use is one shard's worth of (unpadded) episode data. Dropping the writer without
/// `finish` leaves shard files but no `dataset.json`: the directory then opens as
/// [`DatasetError::Incomplete`] and must be rewritten with [`DatasetWriter::overwrite`].
pub struct DatasetWriter {
    meta: DatasetMeta,
    core: GroupWriter,
}

impl fmt::Debug for DatasetWriter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("DatasetWriter")
            .field("dir", &self.core.dir)
            .field("episodes", &self.meta.episodes.len())
            .field("shards_written", &self.core.shards.len())
            .finish()
    }
}

impl DatasetWriter {
    /// Starts a dataset in `dir` (created if missing).
    ///
    /// Refuses a directory that already holds a `dataset.json` or shard files of an unfinished
    /// dataset ([`DatasetError::Exists`]); other files in it are left alone. Use
    /// [`DatasetWriter::overwrite`] to replace an existing dataset.
    pub fn create(dir: impl AsRef<Path>, spec: DatasetSpec) -> Result<Self> {
        let dir = dir.as_ref();
        if dir.join(META_FILE).exists() {
            return Err(DatasetError::Exists {
                path: dir.to_path_buf(),
                msg: format!(
                    "already contains a dataset ({META_FILE} exists); use DatasetWriter::overwrite to replace it"
                ),
            });
        }
        if let Some(file) = existing_shard_files(dir)?.first() {
            return Err(DatasetError::Exists {
                path: dir.to_path_buf(),
                msg: format!(
                    "contains shard files of an unfinished dataset (e.g. {file}); use DatasetWriter::overwrite to replace them"
                ),
            });
        }
        Self::start(dir, spec)
    }

    /// Like [`create`](Self::create), but first deletes an existing dataset in `dir`:
    /// `dataset.json` first (so a crash leaves an incomplete, not an inconsistent, dataset), then
    /// every shard-like `*.safetensors` file and leftover temporary file. Other files stay.
    pub fn overwrite(dir: impl AsRef<Path>, spec: DatasetSpec) -> Result<Self> {
        let dir = dir.as_ref();
        // Validate the spec before deleting anything.
        validate_spec(dir, &spec)?;
        let meta_path = dir.join(META_FILE);
        match fs::remove_file(&meta_path) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::NotFound => {}
            Err(e) => return Err(DatasetError::io(&meta_path)(e)),
        }
        for file in existing_shard_files(dir)? {
            let path = dir.join(&file);
            fs::remove_file(&path).map_err(DatasetError::io(&path))?;
        }
        Self::start(dir, spec)
    }

    fn start(dir: &Path, spec: DatasetSpec) -> Result<Self> {
        validate_spec(dir, &spec)?;
        fs::create_dir_all(dir).map_err(DatasetError::io(dir))?;
        let meta = DatasetMeta {
            format: FORMAT_NAME.to_string(),
            version: FORMAT_VERSION,
            env: spec.env,
            policy: spec.policy,
            seed: spec.seed,
            max_len: spec.max_len,
            episodes_per_shard: spec.episodes_per_shard,
            episodes: Vec::new(),
            groups: Vec::new(),
            extra: spec.extra,
        };
        let core = GroupWriter {
            dir: dir.to_path_buf(),
            group: CORE_GROUP.to_string(),
            generation: 0,
            fields: spec.fields,
            max_len: spec.max_len,
            episodes_per_shard: spec.episodes_per_shard,
            buffer: Vec::new(),
            flushed: 0,
            shards: Vec::new(),
        };
        Ok(Self { meta, core })
    }

    /// Adds an episode. Checks its length and that it has exactly the spec's fields with the
    /// right dtypes and lengths (errors name the field); writes a shard when one is full.
    pub fn push(&mut self, episode: EpisodeRecord) -> Result<()> {
        let index = self.meta.episodes.len();
        validate_episode_len(&self.core.dir, index, episode.seed, episode.len, self.meta.max_len)?;
        self.core.push(episode.len, episode.fields)?;
        self.meta.episodes.push(EpisodeMeta {
            seed: episode.seed,
            len: episode.len,
            success: episode.success,
        });
        Ok(())
    }

    /// Number of episodes pushed so far.
    pub fn num_episodes(&self) -> usize {
        self.meta.episodes.len()
    }

    /// The dataset directory.
    pub fn dir(&self) -> &Path {
        &self.core.dir
    }

    /// Writes the last (partial) shard and then `dataset.json`, both atomically.
    pub fn finish(mut self) -> Result<DatasetMeta> {
        self.core.flush()?;
        let core = self.core;
        self.meta.groups =
            vec![GroupMeta { name: core.group, fields: core.fields, shards: core.shards }];
        self.meta.write(&core.dir)?;
        Ok(self.meta)
    }
}

fn validate_spec(dir: &Path, spec: &DatasetSpec) -> Result<()> {
    validate_layout(dir, spec.max_len, spec.episodes_per_shard)?;
    validate_fields(dir, &spec.fields, spec.episodes_per_shard, spec.max_len)
}

/// Shard-like files and leftover temporary files of an atomic write in `dir` (sorted).
fn existing_shard_files(dir: &Path) -> Result<Vec<String>> {
    let entries = match fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(DatasetError::io(dir)(e)),
    };
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(DatasetError::io(dir))?;
        let Ok(name) = entry.file_name().into_string() else { continue };
        let is_temp = name.starts_with('.') && name.ends_with(".tmp") && name.contains(SHARD_EXT);
        let is_temp_meta = name.starts_with(&format!(".{META_FILE}.")) && name.ends_with(".tmp");
        if looks_like_shard_file(&name) || is_temp || is_temp_meta {
            files.push(name);
        }
    }
    files.sort();
    Ok(files)
}

// ---------------------------------------------------------------------------------------------
// Dataset (read side)
// ---------------------------------------------------------------------------------------------

/// How [`Dataset::extend_f32`] and the `*_padded` readers treat steps past the episode's end.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pad {
    /// No padding: every requested step must lie inside the episode, or it is an error.
    None,
    /// Steps past the end read as zeros (what the shard stores there).
    Zeros,
    /// Steps past the end repeat the episode's last step (as the original `GoalDataset`).
    RepeatLast,
}

/// A memory-mapped shard file with the byte offset of each field's tensor data.
struct MappedShard {
    path: PathBuf,
    map: Mmap,
    /// Absolute offset in `map` of each field's data, in the group's field order.
    offsets: Vec<usize>,
}

/// An opened dataset. Cheap reads of single episodes or step ranges straight from the
/// memory-mapped shards. `Send + Sync`: share it across reader threads by reference.
pub struct Dataset {
    dir: PathBuf,
    meta: DatasetMeta,
    /// Field name -> (group index, field index in the group).
    index: HashMap<String, (usize, usize)>,
    /// Per group, per shard.
    shards: Vec<Vec<MappedShard>>,
}

impl fmt::Debug for Dataset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Dataset")
            .field("dir", &self.dir)
            .field("episodes", &self.meta.episodes.len())
            .field("fields", &self.index.keys().collect::<Vec<_>>())
            .finish()
    }
}

/// Element types readable from a dataset.
trait Element: Copy + Default {
    const DTYPE: DType;
    fn decode(bytes: &[u8], out: &mut Vec<Self>);
}

impl Element for f32 {
    const DTYPE: DType = DType::F32;
    fn decode(bytes: &[u8], out: &mut Vec<Self>) {
        out.extend(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])));
    }
}

impl Element for u8 {
    const DTYPE: DType = DType::U8;
    fn decode(bytes: &[u8], out: &mut Vec<Self>) {
        out.extend_from_slice(bytes);
    }
}

impl Dataset {
    /// Opens a dataset: parses and validates `dataset.json`, memory-maps every shard, checks
    /// each shard's size and XXH3 checksum (reads every byte once), parses the safetensors
    /// headers and checks every tensor's dtype and shape against the field specs.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        Self::open_impl(dir.as_ref(), true)
    }

    /// Like [`open`](Self::open) but without the checksum pass (sizes, headers, dtypes and
    /// shapes are still checked). For very large image datasets.
    pub fn open_unverified(dir: impl AsRef<Path>) -> Result<Self> {
        Self::open_impl(dir.as_ref(), false)
    }

    fn open_impl(dir: &Path, verify: bool) -> Result<Self> {
        let meta = DatasetMeta::read(dir)?;
        let meta_path = dir.join(META_FILE);
        let mut index = HashMap::new();
        let mut shards = Vec::with_capacity(meta.groups.len());
        for (gi, group) in meta.groups.iter().enumerate() {
            for (fi, field) in group.fields.iter().enumerate() {
                index.insert(field.name.clone(), (gi, fi));
            }
            let mut mapped = Vec::with_capacity(group.shards.len());
            for shard in &group.shards {
                mapped.push(map_shard(dir, &meta_path, &meta, group, shard, verify)?);
            }
            shards.push(mapped);
        }
        Ok(Self { dir: dir.to_path_buf(), meta, index, shards })
    }

    /// The parsed `dataset.json`.
    pub fn meta(&self) -> &DatasetMeta {
        &self.meta
    }

    /// The dataset directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Number of episodes.
    pub fn num_episodes(&self) -> usize {
        self.meta.episodes.len()
    }

    /// Maximum episode length (padded length of per-step tensors).
    pub fn max_len(&self) -> usize {
        self.meta.max_len
    }

    /// Metadata of episode `ep`, or `None` if out of range.
    pub fn episode(&self, ep: usize) -> Option<&EpisodeMeta> {
        self.meta.episodes.get(ep)
    }

    /// Number of valid steps of episode `ep`.
    ///
    /// # Panics
    /// If `ep >= num_episodes()` (like slice indexing; use [`episode`](Self::episode) to check).
    pub fn episode_len(&self, ep: usize) -> usize {
        self.meta.episodes[ep].len
    }

    /// Whether the dataset has a field of this name (in any group).
    pub fn has_field(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// The spec of a field.
    pub fn field_spec(&self, name: &str) -> Option<&FieldSpec> {
        let &(g, f) = self.index.get(name)?;
        Some(&self.meta.groups[g].fields[f])
    }

    /// All field specs, group by group.
    pub fn fields(&self) -> impl Iterator<Item = &FieldSpec> {
        self.meta.groups.iter().flat_map(|g| g.fields.iter())
    }

    /// Training windows `(episode, start)`: for every episode, `start` in `0..len - 1` (so
    /// `len - 1` windows per episode, none for a 1-step episode), as the original EC-Diffuser
    /// `GoalDataset`. `horizon` does not restrict the starts (again as the original): a window
    /// `start..start + horizon` may run past the episode's end; read it with
    /// [`read_f32_padded`](Self::read_f32_padded) / [`extend_f32`](Self::extend_f32).
    pub fn windows(&self, horizon: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
        let _ = horizon;
        self.meta
            .episodes
            .iter()
            .enumerate()
            .flat_map(|(ep, e)| (0..e.len.saturating_sub(1)).map(move |start| (ep, start)))
    }

    /// Number of items [`windows`](Self::windows) yields.
    pub fn num_windows(&self) -> usize {
        self.meta.episodes.iter().map(|e| e.len.saturating_sub(1)).sum()
    }

    /// Steps `steps` of a per-step `f32` field of episode `ep` (flat, `steps.len() * item_len`
    /// values). Every step must lie inside the episode's valid length.
    pub fn read_f32(&self, name: &str, ep: usize, steps: Range<usize>) -> Result<Vec<f32>> {
        let mut out = Vec::new();
        self.extend_steps(name, ep, steps, Pad::None, &mut out)?;
        Ok(out)
    }

    /// Steps `steps` of a per-step `u8` field of episode `ep`.
    pub fn read_u8(&self, name: &str, ep: usize, steps: Range<usize>) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.extend_steps(name, ep, steps, Pad::None, &mut out)?;
        Ok(out)
    }

    /// Like [`read_f32`](Self::read_f32), but steps past the episode's end are padded as `pad`
    /// says (any `steps.end` is allowed).
    pub fn read_f32_padded(
        &self,
        name: &str,
        ep: usize,
        steps: Range<usize>,
        pad: Pad,
    ) -> Result<Vec<f32>> {
        let mut out = Vec::new();
        self.extend_steps(name, ep, steps, pad, &mut out)?;
        Ok(out)
    }

    /// Like [`read_u8`](Self::read_u8), but steps past the episode's end are padded as `pad` says.
    pub fn read_u8_padded(
        &self,
        name: &str,
        ep: usize,
        steps: Range<usize>,
        pad: Pad,
    ) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.extend_steps(name, ep, steps, pad, &mut out)?;
        Ok(out)
    }

    /// Appends steps `steps` of a per-step `f32` field to `out` (for assembling batches without
    /// intermediate allocations). On error `out` is left unchanged.
    pub fn extend_f32(
        &self,
        name: &str,
        ep: usize,
        steps: Range<usize>,
        pad: Pad,
        out: &mut Vec<f32>,
    ) -> Result<()> {
        self.extend_steps(name, ep, steps, pad, out)
    }

    /// Appends steps `steps` of a per-step `u8` field to `out`.
    pub fn extend_u8(
        &self,
        name: &str,
        ep: usize,
        steps: Range<usize>,
        pad: Pad,
        out: &mut Vec<u8>,
    ) -> Result<()> {
        self.extend_steps(name, ep, steps, pad, out)
    }

    /// A per-episode `f32` field's item, or all valid steps of a per-step `f32` field.
    pub fn read_episode_f32(&self, name: &str, ep: usize) -> Result<Vec<f32>> {
        self.read_episode(name, ep)
    }

    /// A per-episode `u8` field's item, or all valid steps of a per-step `u8` field.
    pub fn read_episode_u8(&self, name: &str, ep: usize) -> Result<Vec<u8>> {
        self.read_episode(name, ep)
    }

    /// Adds a new group of fields to the dataset in `dir` without touching existing shards.
    ///
    /// `fill(episode)` is called for every episode in order and returns that episode's values
    /// of the new fields (checked like [`DatasetWriter::push`]). Shards are written with the
    /// dataset's episode partition, then `dataset.json` is atomically rewritten with the new
    /// group; a failure before that leaves the dataset unchanged (new shards are removed). An
    /// already open [`Dataset`] is unaffected; reopen to see the group. Returns the new metadata.
    ///
    /// Refuses a group name or field name that already exists (see
    /// [`replace_group`](Self::replace_group)). Not safe against concurrent writers of the same
    /// directory.
    pub fn add_group(
        dir: impl AsRef<Path>,
        group: &str,
        fields: Vec<FieldSpec>,
        fill: impl FnMut(usize) -> Result<Vec<(String, FieldData)>>,
    ) -> Result<DatasetMeta> {
        write_group(dir.as_ref(), group, fields, fill, false)
    }

    /// Like [`add_group`](Self::add_group), but if the group exists it is replaced: new shard
    /// files are written under fresh names, `dataset.json` is switched to them atomically, then
    /// the old shard files are deleted. Field names may repeat those of the replaced group only.
    pub fn replace_group(
        dir: impl AsRef<Path>,
        group: &str,
        fields: Vec<FieldSpec>,
        fill: impl FnMut(usize) -> Result<Vec<(String, FieldData)>>,
    ) -> Result<DatasetMeta> {
        write_group(dir.as_ref(), group, fields, fill, true)
    }

    // --- internals -------------------------------------------------------------------------

    /// Looks up a field and checks its dtype.
    fn lookup<T: Element>(&self, name: &str) -> Result<(usize, usize, &FieldSpec)> {
        let &(g, f) = self.index.get(name).ok_or_else(|| {
            let known: Vec<&str> = self.fields().map(|f| f.name.as_str()).collect();
            DatasetError::field(
                &self.dir,
                name,
                format!("does not exist in this dataset (fields: {})", known.join(", ")),
            )
        })?;
        let spec = &self.meta.groups[g].fields[f];
        if spec.dtype != T::DTYPE {
            return Err(DatasetError::field(
                &self.dir,
                name,
                format!("is {}, not {} (use the {} readers)", spec.dtype, T::DTYPE, spec.dtype),
            ));
        }
        Ok((g, f, spec))
    }

    fn check_episode(&self, ep: usize) -> Result<usize> {
        self.meta.episodes.get(ep).map(|e| e.len).ok_or_else(|| {
            DatasetError::invalid(
                &self.dir,
                format!(
                    "episode {ep} out of range (the dataset has {} episodes)",
                    self.meta.episodes.len()
                ),
            )
        })
    }

    /// Bytes of `items` consecutive items of field `(g, f)` of episode `ep`, starting at item
    /// `first` (a step index for per-step fields, 0 for per-episode fields).
    fn bytes(&self, g: usize, f: usize, ep: usize, first: usize, items: usize) -> Result<&[u8]> {
        let spec = &self.meta.groups[g].fields[f];
        let eps = self.meta.episodes_per_shard;
        let shard = &self.shards[g][ep / eps];
        let start = shard.offsets[f]
            + (ep % eps) * spec.episode_stride(self.meta.max_len)
            + first * spec.item_bytes();
        let end = start + items * spec.item_bytes();
        shard.map.get(start..end).ok_or_else(|| {
            DatasetError::invalid(
                &shard.path,
                format!("field '{}': read past the end of the shard", spec.name),
            )
        })
    }

    fn extend_steps<T: Element>(
        &self,
        name: &str,
        ep: usize,
        steps: Range<usize>,
        pad: Pad,
        out: &mut Vec<T>,
    ) -> Result<()> {
        let (g, f, spec) = self.lookup::<T>(name)?;
        if !spec.per_step {
            return Err(DatasetError::field(
                &self.dir,
                name,
                "is per-episode, it has no steps (use read_episode_f32/read_episode_u8)",
            ));
        }
        let len = self.check_episode(ep)?;
        if steps.start > steps.end || (pad == Pad::None && steps.end > len) {
            return Err(DatasetError::field(
                &self.dir,
                name,
                format!(
                    "steps {}..{} out of range for episode {ep} (valid steps 0..{len})",
                    steps.start, steps.end
                ),
            ));
        }
        let valid = steps.start.min(len)..steps.end.min(len);
        let padded = steps.len() - valid.len();
        let item = spec.item_len();
        // Fetch everything before touching `out`, so that it is unchanged on error.
        let valid_bytes = self.bytes(g, f, ep, valid.start, valid.len())?;
        let last_bytes = match pad {
            Pad::RepeatLast if padded > 0 => Some(self.bytes(g, f, ep, len - 1, 1)?),
            _ => None,
        };
        out.reserve(steps.len() * item);
        T::decode(valid_bytes, out);
        match last_bytes {
            Some(last) => {
                let at = out.len();
                T::decode(last, out);
                for _ in 1..padded {
                    out.extend_from_within(at..at + item);
                }
            }
            None => out.resize(out.len() + padded * item, T::default()),
        }
        Ok(())
    }

    fn read_episode<T: Element>(&self, name: &str, ep: usize) -> Result<Vec<T>> {
        let (g, f, spec) = self.lookup::<T>(name)?;
        let len = self.check_episode(ep)?;
        let items = if spec.per_step { len } else { 1 };
        let mut out = Vec::with_capacity(items * spec.item_len());
        T::decode(self.bytes(g, f, ep, 0, items)?, &mut out);
        Ok(out)
    }
}

/// Opens, checks and maps one shard.
fn map_shard(
    dir: &Path,
    meta_path: &Path,
    meta: &DatasetMeta,
    group: &GroupMeta,
    shard: &ShardMeta,
    verify: bool,
) -> Result<MappedShard> {
    let path = dir.join(&shard.file);
    let file = fs::File::open(&path).map_err(DatasetError::io(&path))?;
    let on_disk = file.metadata().map_err(DatasetError::io(&path))?.len();
    if on_disk < shard.bytes {
        return Err(DatasetError::Truncated { path, on_disk, recorded: shard.bytes });
    }
    if on_disk > shard.bytes {
        return Err(DatasetError::SizeMismatch { path, on_disk, recorded: shard.bytes });
    }
    // SAFETY: the map is read-only. Shard files are never modified in place by this crate (every
    // write goes to a new file that is renamed into place, so an existing mapping keeps the old
    // inode). Modifying a shard by other means while it is mapped is documented as unsupported.
    let map = unsafe { Mmap::map(&file) }.map_err(DatasetError::io(&path))?;
    if verify {
        let expected = parse_xxh3(&shard.xxh3).ok_or_else(|| {
            DatasetError::invalid(meta_path, format!("bad xxh3 for {}", shard.file))
        })?;
        if xxh3_64(&map) != expected {
            return Err(DatasetError::ChecksumMismatch {
                path: meta_path.to_path_buf(),
                file: shard.file.clone(),
            });
        }
    }
    let (header_len, header) = SafeTensors::read_metadata(&map)
        .map_err(|error| DatasetError::Safetensors { path: path.clone(), error })?;
    let data_start = HEADER_LEN_BYTES + header_len;

    if let Some(info) = header.metadata() {
        let check = |key: &str, expected: String| -> Result<()> {
            match info.get(key) {
                Some(found) if *found != expected => Err(DatasetError::invalid(
                    &path,
                    format!("shard header says {key} = {found}, {META_FILE} says {expected}"),
                )),
                _ => Ok(()),
            }
        };
        check("group", group.name.clone())?;
        check("first_episode", shard.first_episode.to_string())?;
        check("num_episodes", shard.num_episodes.to_string())?;
    }

    let mut offsets = Vec::with_capacity(group.fields.len());
    for spec in &group.fields {
        let info = header
            .info(&spec.name)
            .ok_or_else(|| DatasetError::field(&path, &spec.name, "is missing from the shard"))?;
        if info.dtype != spec.dtype.safetensors() {
            return Err(DatasetError::field(
                &path,
                &spec.name,
                format!("has dtype {}, expected {}", info.dtype, spec.dtype.safetensors()),
            ));
        }
        let expected = spec.tensor_shape(shard.num_episodes, meta.max_len);
        if info.shape != expected {
            return Err(DatasetError::field(
                &path,
                &spec.name,
                format!("has shape {:?}, expected {expected:?}", info.shape),
            ));
        }
        offsets.push(data_start + info.data_offsets.0);
    }
    let mut extra: Vec<String> = header
        .tensors()
        .into_keys()
        .filter(|name| !group.fields.iter().any(|f| f.name == *name))
        .collect();
    extra.sort();
    if let Some(name) = extra.first() {
        return Err(DatasetError::invalid(
            &path,
            format!(
                "unexpected tensor '{name}' (not a field of group '{}' in {META_FILE})",
                group.name
            ),
        ));
    }
    Ok(MappedShard { path, map, offsets })
}

fn write_group(
    dir: &Path,
    group: &str,
    fields: Vec<FieldSpec>,
    mut fill: impl FnMut(usize) -> Result<Vec<(String, FieldData)>>,
    replace: bool,
) -> Result<DatasetMeta> {
    let meta_path = dir.join(META_FILE);
    let mut meta = DatasetMeta::read(dir)?;
    validate_group_name(&meta_path, group)?;
    if fields.is_empty() {
        return Err(DatasetError::invalid(&meta_path, format!("group '{group}' has no fields")));
    }
    validate_fields(&meta_path, &fields, meta.episodes_per_shard, meta.max_len)?;
    let existing = meta.groups.iter().position(|g| g.name == group);
    if existing.is_some() && !replace {
        return Err(DatasetError::invalid(
            &meta_path,
            format!("group '{group}' already exists (use Dataset::replace_group to rewrite it)"),
        ));
    }
    for field in &fields {
        if let Some((other, _)) = meta.field(&field.name)
            && other.name != group
        {
            return Err(DatasetError::field(
                &meta_path,
                &field.name,
                format!("already exists in group '{}'", other.name),
            ));
        }
    }

    // Fresh file names: a generation none of whose names is referenced by dataset.json.
    let referenced: HashSet<&str> =
        meta.groups.iter().flat_map(|g| g.shards.iter().map(|s| s.file.as_str())).collect();
    let num_shards = meta.num_shards();
    let generation = (0..)
        .find(|&g| {
            (0..num_shards).all(|i| !referenced.contains(shard_file_name(group, g, i).as_str()))
        })
        .unwrap_or(0);

    let mut writer = GroupWriter {
        dir: dir.to_path_buf(),
        group: group.to_string(),
        generation,
        fields,
        max_len: meta.max_len,
        episodes_per_shard: meta.episodes_per_shard,
        buffer: Vec::new(),
        flushed: 0,
        shards: Vec::new(),
    };
    let result = (|| {
        for (ep, episode) in meta.episodes.iter().enumerate() {
            let data = fill(ep).map_err(|error| DatasetError::Fill {
                path: dir.to_path_buf(),
                group: group.to_string(),
                episode: ep,
                error: Box::new(error),
            })?;
            writer.push(episode.len, data)?;
        }
        writer.flush()
    })();
    if let Err(e) = result {
        writer.remove_written();
        return Err(e);
    }

    let new_group = GroupMeta {
        name: writer.group.clone(),
        fields: writer.fields.clone(),
        shards: writer.shards.clone(),
    };
    let old = match existing {
        Some(i) => Some(std::mem::replace(&mut meta.groups[i], new_group)),
        None => {
            meta.groups.push(new_group);
            None
        }
    };
    if let Err(e) = meta.write(dir) {
        writer.remove_written();
        return Err(e);
    }
    if let Some(old) = old {
        let still_used: HashSet<&str> =
            meta.groups.iter().flat_map(|g| g.shards.iter().map(|s| s.file.as_str())).collect();
        for shard in old.shards.iter().filter(|s| !still_used.contains(s.file.as_str())) {
            let _ = fs::remove_file(dir.join(&shard.file));
        }
    }
    Ok(meta)
}

// ---------------------------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;

    const LENS: [usize; 7] = [6, 1, 4, 6, 2, 5, 3];
    const MAX_LEN: usize = 6;

    fn spec() -> DatasetSpec {
        DatasetSpec {
            env: serde_json::json!({"task": "push", "cubes": 2}),
            policy: "expert".into(),
            seed: 7,
            max_len: MAX_LEN,
            episodes_per_shard: 3,
            fields: vec![
                FieldSpec::step_f32("actions", [3]),
                FieldSpec::step_u8("images", [2, 3, 2, 2]),
                FieldSpec::episode_f32("goal", [2, 2]),
                FieldSpec::episode_u8("tag", []),
            ],
            extra: serde_json::json!({"note": "test"}),
        }
    }

    fn actions(ep: usize, len: usize) -> Vec<f32> {
        (0..len * 3).map(|i| ep as f32 * 100.0 + i as f32 * 0.5 - 7.25).collect()
    }

    fn images(ep: usize, len: usize) -> Vec<u8> {
        (0..len * 24).map(|i| ((ep * 37 + i * 11) % 251) as u8).collect()
    }

    fn goal(ep: usize) -> Vec<f32> {
        (0..4).map(|i| -(ep as f32) - i as f32 * 0.125).collect()
    }

    fn episode(ep: usize) -> EpisodeRecord {
        let len = LENS[ep];
        EpisodeRecord::new(1000 + ep as u64, len, ep.is_multiple_of(2))
            .with("images", images(ep, len))
            .with("actions", actions(ep, len))
            .with("goal", goal(ep))
            .with("tag", vec![ep as u8 + 10])
    }

    fn write_dataset(dir: &Path) -> DatasetMeta {
        let mut w = DatasetWriter::create(dir, spec()).expect("create");
        for ep in 0..LENS.len() {
            w.push(episode(ep)).expect("push");
        }
        w.finish().expect("finish")
    }

    fn tmp_dataset() -> (tempfile::TempDir, PathBuf) {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path().join("ds");
        write_dataset(&dir);
        (tmp, dir)
    }

    fn err_string<T: fmt::Debug>(r: Result<T>) -> String {
        r.expect_err("expected an error").to_string()
    }

    fn file_names(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = fs::read_dir(dir)
            .expect("ls")
            .map(|e| e.expect("entry").file_name().into_string().expect("utf8"))
            .collect();
        names.sort();
        names
    }

    fn edit_meta(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
        let path = dir.join(META_FILE);
        let mut v: serde_json::Value =
            serde_json::from_slice(&fs::read(&path).expect("read")).expect("json");
        edit(&mut v);
        fs::write(&path, serde_json::to_vec(&v).expect("ser")).expect("write");
    }

    #[test]
    fn dataset_and_error_are_send_sync() {
        fn check<T: Send + Sync>() {}
        check::<Dataset>();
        check::<DatasetError>();
    }

    #[test]
    fn round_trip() {
        let (_tmp, dir) = tmp_dataset();
        assert_eq!(
            file_names(&dir),
            [
                "core-00000.safetensors",
                "core-00001.safetensors",
                "core-00002.safetensors",
                "dataset.json"
            ]
        );
        let ds = Dataset::open(&dir).expect("open");
        let meta = ds.meta();
        assert_eq!((meta.format.as_str(), meta.version), (FORMAT_NAME, FORMAT_VERSION));
        assert_eq!(meta.env["cubes"], 2);
        assert_eq!(meta.extra["note"], "test");
        assert_eq!((meta.policy.as_str(), meta.seed), ("expert", 7));
        let shards = &meta.groups[0].shards;
        assert_eq!(shards.iter().map(|s| s.num_episodes).collect::<Vec<_>>(), [3, 3, 1]);
        assert_eq!(shards.iter().map(|s| s.first_episode).collect::<Vec<_>>(), [0, 3, 6]);

        assert_eq!(ds.num_episodes(), LENS.len());
        assert!(ds.has_field("actions") && ds.has_field("tag") && !ds.has_field("particles"));
        assert_eq!(ds.field_spec("images"), Some(&FieldSpec::step_u8("images", [2, 3, 2, 2])));
        for (ep, &len) in LENS.iter().enumerate() {
            let e = ds.episode(ep).expect("episode");
            assert_eq!((e.seed, e.len, e.success), (1000 + ep as u64, len, ep.is_multiple_of(2)));
            assert_eq!(ds.episode_len(ep), len);
            assert_eq!(ds.read_episode_f32("actions", ep).expect("actions"), actions(ep, len));
            assert_eq!(ds.read_episode_u8("images", ep).expect("images"), images(ep, len));
            assert_eq!(ds.read_episode_f32("goal", ep).expect("goal"), goal(ep));
            assert_eq!(ds.read_episode_u8("tag", ep).expect("tag"), [ep as u8 + 10]);
            // Every step range.
            for a in 0..=len {
                for b in a..=len {
                    assert_eq!(
                        ds.read_f32("actions", ep, a..b).expect("range"),
                        actions(ep, len)[a * 3..b * 3]
                    );
                    assert_eq!(
                        ds.read_u8("images", ep, a..b).expect("range"),
                        images(ep, len)[a * 24..b * 24]
                    );
                }
            }
            // Padded reads past the end.
            let all = actions(ep, len);
            let zeros = ds.read_f32_padded("actions", ep, 0..len + 3, Pad::Zeros).expect("pad");
            assert_eq!(zeros[..len * 3], all[..]);
            assert!(zeros[len * 3..].iter().all(|&x| x == 0.0) && zeros.len() == (len + 3) * 3);
            let rep =
                ds.read_u8_padded("images", ep, len - 1..len + 2, Pad::RepeatLast).expect("pad");
            let last = &images(ep, len)[(len - 1) * 24..];
            assert_eq!(rep, [last, last, last].concat());
            let mut out = vec![42.0];
            ds.extend_f32("actions", ep, len + 1..len + 3, Pad::RepeatLast, &mut out)
                .expect("extend");
            assert_eq!(out, [&[42.0][..], &all[(len - 1) * 3..], &all[(len - 1) * 3..]].concat());
        }

        let windows: Vec<_> = ds.windows(4).collect();
        let expected: usize = LENS.iter().map(|l| l - 1).sum();
        assert_eq!(windows.len(), expected);
        assert_eq!(ds.num_windows(), expected);
        assert_eq!(windows[..6], [(0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (2, 0)]);
        assert!(windows.iter().all(|&(ep, s)| s + 1 < LENS[ep]));
    }

    #[test]
    fn shards_are_standard_safetensors_with_zero_padding() {
        let (_tmp, dir) = tmp_dataset();
        let bytes = fs::read(dir.join("core-00001.safetensors")).expect("read");
        let st = SafeTensors::deserialize(&bytes).expect("deserialize");
        let t = st.tensor("actions").expect("actions");
        assert_eq!((t.dtype(), t.shape()), (Dtype::F32, &[3, MAX_LEN, 3][..]));
        let values: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        for (local, ep) in (3..6).enumerate() {
            let row = &values[local * MAX_LEN * 3..(local + 1) * MAX_LEN * 3];
            assert_eq!(row[..LENS[ep] * 3], actions(ep, LENS[ep])[..]);
            assert!(row[LENS[ep] * 3..].iter().all(|&x| x == 0.0));
        }
        let t = st.tensor("goal").expect("goal");
        assert_eq!((t.dtype(), t.shape()), (Dtype::F32, &[3, 2, 2][..]));
        let t = st.tensor("tag").expect("tag");
        assert_eq!((t.dtype(), t.shape(), t.data()), (Dtype::U8, &[3][..], &[13, 14, 15][..]));
    }

    #[test]
    fn the_same_episodes_give_the_same_bytes() {
        // Every write builds its shard headers afresh, and a `HashMap` built afresh iterates in
        // an order of its own, so an unordered header would differ between the three writes.
        let tmp = tempfile::tempdir().expect("tempdir");
        let dirs: Vec<PathBuf> = (0..3).map(|i| tmp.path().join(format!("ds{i}"))).collect();
        for dir in &dirs {
            write_dataset(dir);
        }
        for name in file_names(&dirs[0]) {
            let first = fs::read(dirs[0].join(&name)).expect("read");
            for dir in &dirs[1..] {
                assert!(fs::read(dir.join(&name)).expect("read") == first, "{name} differs");
            }
        }
        let bytes = fs::read(dirs[0].join("core-00001.safetensors")).expect("read");
        let (_, header) = SafeTensors::read_metadata(&bytes).expect("header");
        let info = header.metadata().as_ref().expect("__metadata__");
        assert_eq!((info["group"].as_str(), info["first_episode"].as_str()), ("core", "3"));
    }

    #[test]
    fn empty_dataset_round_trips() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let meta =
            DatasetWriter::create(tmp.path(), spec()).expect("create").finish().expect("finish");
        assert!(meta.groups[0].shards.is_empty());
        let ds = Dataset::open(tmp.path()).expect("open");
        assert_eq!((ds.num_episodes(), ds.windows(8).count()), (0, 0));
    }

    #[test]
    fn truncated_shard_is_reported() {
        let (_tmp, dir) = tmp_dataset();
        let path = dir.join("core-00001.safetensors");
        let len = fs::metadata(&path).expect("meta").len();
        fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .expect("open")
            .set_len(len - 10)
            .expect("truncate");
        let err = Dataset::open_unverified(&dir).expect_err("truncated");
        assert!(matches!(err, DatasetError::Truncated { .. }), "{err}");
        let msg = err.to_string();
        assert!(msg.contains("truncated") && msg.contains("core-00001.safetensors"), "{msg}");
        assert!(
            msg.contains(&format!("{} bytes on disk, dataset.json records {len}", len - 10)),
            "{msg}"
        );
        assert!(Dataset::open(&dir).is_err());
    }

    #[test]
    fn corrupted_shard_fails_checksum_but_opens_unverified() {
        let (_tmp, dir) = tmp_dataset();
        let path = dir.join("core-00000.safetensors");
        let mut bytes = fs::read(&path).expect("read");
        let last = bytes.len() - 1; // the last tensor's data (u8 "tag" of episode 2)
        bytes[last] ^= 0x5a;
        fs::write(&path, &bytes).expect("write");
        let err = Dataset::open(&dir).expect_err("corrupted");
        assert!(matches!(err, DatasetError::ChecksumMismatch { .. }), "{err}");
        let msg = err.to_string();
        assert!(
            msg.contains("dataset.json")
                && msg.contains("checksum mismatch for core-00000.safetensors"),
            "{msg}"
        );
        let ds = Dataset::open_unverified(&dir).expect("unverified open");
        assert_eq!(ds.read_episode_u8("tag", 2).expect("tag"), [12 ^ 0x5a]);
    }

    #[test]
    fn corrupted_dataset_json_is_reported() {
        let (_tmp, dir) = tmp_dataset();
        let path = dir.join(META_FILE);
        let good = fs::read(&path).expect("read");
        let restore = || fs::write(&path, &good).expect("restore");

        fs::write(&path, b"{ not json").expect("write");
        let msg = err_string(Dataset::open(&dir));
        assert!(msg.contains("dataset.json") && msg.contains("invalid JSON"), "{msg}");

        restore();
        edit_meta(&dir, |v| v["version"] = 3.into());
        let msg = err_string(Dataset::open(&dir));
        assert!(
            msg.ends_with(
                "dataset.json: format version 3 is newer than this build understands (1)"
            ),
            "{msg}"
        );

        // A newer version may have another schema: the version error must win over schema errors.
        restore();
        edit_meta(&dir, |v| {
            v["version"] = 2.into();
            v.as_object_mut().expect("object").remove("episodes");
        });
        let msg = err_string(Dataset::open(&dir));
        assert!(msg.contains("format version 2 is newer"), "{msg}");

        restore();
        edit_meta(&dir, |v| v["format"] = "something-else".into());
        let msg = err_string(Dataset::open(&dir));
        assert!(
            msg.contains("dataset.json") && msg.contains("unknown format \"something-else\""),
            "{msg}"
        );

        restore();
        edit_meta(&dir, |v| {
            v.as_object_mut().expect("object").remove("max_len");
        });
        let msg = err_string(Dataset::open(&dir));
        assert!(msg.contains("dataset.json") && msg.contains("missing field `max_len`"), "{msg}");

        restore();
        edit_meta(&dir, |v| v["episodes"][2]["len"] = 9.into());
        let msg = err_string(Dataset::open(&dir));
        assert!(
            msg.contains("dataset.json")
                && msg.contains("episode 2")
                && msg.contains("exceeds max_len 6"),
            "{msg}"
        );

        restore();
        edit_meta(&dir, |v| v["episodes"][4]["len"] = 0.into());
        let msg = err_string(Dataset::open(&dir));
        assert!(msg.contains("episode 4") && msg.contains("len is 0"), "{msg}");

        restore();
        edit_meta(&dir, |v| v["groups"][0]["fields"][1]["name"] = "actions".into());
        let msg = err_string(Dataset::open(&dir));
        assert!(msg.contains("dataset.json: field 'actions' is defined twice"), "{msg}");

        restore();
        edit_meta(&dir, |v| {
            v["groups"][0]["shards"].as_array_mut().expect("array").pop();
        });
        let msg = err_string(Dataset::open(&dir));
        assert!(
            msg.contains("dataset.json")
                && msg.contains("shards cover episodes 0..6, but 7 episodes"),
            "{msg}"
        );

        restore();
        edit_meta(&dir, |v| v["groups"][0]["shards"][1]["first_episode"] = 2.into());
        let msg = err_string(Dataset::open(&dir));
        assert!(
            msg.contains("shard 1 (core-00001.safetensors): first_episode is 2, expected 3"),
            "{msg}"
        );

        restore();
        edit_meta(&dir, |v| v["groups"][0]["fields"][0]["dtype"] = "f16".into());
        let msg = err_string(Dataset::open(&dir));
        assert!(msg.contains("dataset.json") && msg.contains("unknown variant `f16`"), "{msg}");

        restore();
        Dataset::open(&dir).expect("restored dataset opens");
    }

    #[test]
    fn shape_mismatch_names_file_and_field() {
        let (_tmp, dir) = tmp_dataset();
        edit_meta(&dir, |v| v["groups"][0]["fields"][1]["shape"] = serde_json::json!([2, 3, 2, 1]));
        let msg = err_string(Dataset::open(&dir));
        assert!(
            msg.contains("core-00000.safetensors: field 'images' has shape [3, 6, 2, 3, 2, 2], expected [3, 6, 2, 3, 2, 1]"),
            "{msg}"
        );
        // A field listed in dataset.json but absent from the shard.
        let (_tmp, dir) = tmp_dataset();
        edit_meta(&dir, |v| v["groups"][0]["fields"][3]["name"] = "label".into());
        let msg = err_string(Dataset::open(&dir));
        assert!(
            msg.contains("core-00000.safetensors: field 'label' is missing from the shard"),
            "{msg}"
        );
    }

    #[test]
    fn push_validates_fields() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let mut w = DatasetWriter::create(tmp.path(), spec()).expect("create");

        let mut ep = episode(0);
        ep.fields[1] = ("actions".into(), FieldData::F32(vec![0.0; 17]));
        let msg = err_string(w.push(ep));
        assert!(msg.contains("field 'actions' has 17 values, expected 18"), "{msg}");

        let mut ep = episode(0);
        ep.fields.retain(|(n, _)| n != "goal");
        let msg = err_string(w.push(ep));
        assert!(msg.contains("field 'goal' is missing"), "{msg}");

        let msg = err_string(w.push(episode(0).with("bogus", vec![1.0f32])));
        assert!(msg.contains("field 'bogus' is not in the spec"), "{msg}");

        let msg = err_string(w.push(episode(0).with("tag", vec![1u8])));
        assert!(msg.contains("field 'tag' is given twice"), "{msg}");

        let mut ep = episode(0);
        ep.fields[0] = ("images".into(), FieldData::F32(vec![0.0; 6 * 24]));
        let msg = err_string(w.push(ep));
        assert!(msg.contains("field 'images' has f32 data, expected u8"), "{msg}");

        let mut ep = episode(0);
        ep.len = MAX_LEN + 1;
        let msg = err_string(w.push(ep));
        assert!(msg.contains("len 7 exceeds max_len 6"), "{msg}");

        assert_eq!(w.num_episodes(), 0, "rejected episodes must not be counted");
        w.push(episode(0)).expect("valid episode");
        assert_eq!(w.finish().expect("finish").episodes.len(), 1);
    }

    #[test]
    fn invalid_specs_are_refused() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let mut s = spec();
        s.fields.push(FieldSpec::step_f32("actions", [1]));
        let msg = err_string(DatasetWriter::create(tmp.path().join("a"), s));
        assert!(msg.contains("field 'actions' is defined twice"), "{msg}");
        let mut s = spec();
        s.episodes_per_shard = 0;
        let msg = err_string(DatasetWriter::create(tmp.path().join("b"), s));
        assert!(msg.contains("episodes_per_shard"), "{msg}");
    }

    #[test]
    fn add_group_then_reopen() {
        let (_tmp, dir) = tmp_dataset();
        let particles = |ep: usize, len: usize| -> Vec<f32> {
            (0..len * 8).map(|i| (ep * 1000 + i) as f32).collect()
        };
        let fields = vec![
            FieldSpec::step_f32("particles", [2, 2, 2]),
            FieldSpec::episode_f32("goal_particles", [2, 2, 2]),
        ];
        let lens = Dataset::open(&dir).expect("open").meta().episodes.clone();
        let meta = Dataset::add_group(&dir, "particles", fields.clone(), |ep| {
            Ok(vec![
                ("particles".into(), particles(ep, lens[ep].len).into()),
                ("goal_particles".into(), vec![ep as f32; 8].into()),
            ])
        })
        .expect("add_group");
        assert_eq!(meta.groups.len(), 2);
        assert!(dir.join("particles-00002.safetensors").exists());

        let ds = Dataset::open(&dir).expect("reopen");
        for (ep, &len) in LENS.iter().enumerate() {
            assert_eq!(
                ds.read_episode_f32("particles", ep).expect("particles"),
                particles(ep, len)
            );
            assert_eq!(
                ds.read_f32("particles", ep, 0..1).expect("step 0"),
                particles(ep, len)[..8]
            );
            assert_eq!(
                ds.read_episode_f32("goal_particles", ep).expect("goal"),
                vec![ep as f32; 8]
            );
            assert_eq!(ds.read_episode_f32("actions", ep).expect("actions"), actions(ep, len));
            assert_eq!(ds.read_episode_u8("images", ep).expect("images"), images(ep, len));
        }

        // Existing group name, or a field name of another group: refused, nothing changes.
        let before = fs::read(dir.join(META_FILE)).expect("read");
        let msg = err_string(Dataset::add_group(&dir, "particles", fields.clone(), |_| Ok(vec![])));
        assert!(msg.contains("group 'particles' already exists"), "{msg}");
        let msg = err_string(Dataset::add_group(
            &dir,
            "more",
            vec![FieldSpec::step_f32("actions", [3])],
            |_| Ok(vec![]),
        ));
        assert!(msg.contains("field 'actions' already exists in group 'core'"), "{msg}");
        assert_eq!(fs::read(dir.join(META_FILE)).expect("read"), before);

        // Explicit replacement writes fresh files and removes the old ones.
        Dataset::replace_group(
            &dir,
            "particles",
            vec![FieldSpec::episode_u8("goal_particles", [1])],
            |ep| Ok(vec![("goal_particles".into(), vec![ep as u8].into())]),
        )
        .expect("replace");
        let ds = Dataset::open(&dir).expect("reopen");
        assert!(!ds.has_field("particles"));
        assert_eq!(ds.read_episode_u8("goal_particles", 5).expect("goal"), [5]);
        let names = file_names(&dir);
        assert!(names.contains(&"particles.v1-00000.safetensors".to_string()), "{names:?}");
        assert!(!names.contains(&"particles-00000.safetensors".to_string()), "{names:?}");
    }

    #[test]
    fn failed_add_group_leaves_dataset_unchanged() {
        let (_tmp, dir) = tmp_dataset();
        let before_meta = fs::read(dir.join(META_FILE)).expect("read");
        let before_files = file_names(&dir);
        let err = Dataset::add_group(&dir, "enc", vec![FieldSpec::episode_f32("z", [2])], |ep| {
            if ep == 4 {
                Err(DatasetError::external("encoder exploded"))
            } else {
                Ok(vec![("z".into(), vec![0.0, 1.0].into())])
            }
        })
        .expect_err("fill fails");
        let msg = err.to_string();
        assert!(msg.contains("filling group 'enc', episode 4: encoder exploded"), "{msg}");
        // A wrong-length value from the callback names the field.
        let msg = err_string(Dataset::add_group(
            &dir,
            "enc",
            vec![FieldSpec::episode_f32("z", [2])],
            |_| Ok(vec![("z".into(), vec![0.0].into())]),
        ));
        assert!(msg.contains("field 'z' has 1 values, expected 2"), "{msg}");
        assert_eq!(fs::read(dir.join(META_FILE)).expect("read"), before_meta);
        assert_eq!(file_names(&dir), before_files);
    }

    #[test]
    fn unfinished_dataset_is_incomplete() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path().join("crashed");
        let mut w = DatasetWriter::create(&dir, spec()).expect("create");
        for ep in 0..4 {
            w.push(episode(ep)).expect("push");
        }
        drop(w); // crash before finish: one shard on disk, no dataset.json
        assert!(dir.join("core-00000.safetensors").exists());
        let err = Dataset::open(&dir).expect_err("incomplete");
        assert!(matches!(err, DatasetError::Incomplete { .. }), "{err}");
        assert!(err.to_string().contains("incomplete"), "{err}");

        let msg = err_string(DatasetWriter::create(&dir, spec()));
        assert!(msg.contains("unfinished dataset"), "{msg}");
        fs::write(dir.join("notes.txt"), "keep me").expect("write");
        let mut w = DatasetWriter::overwrite(&dir, spec()).expect("overwrite");
        w.push(episode(1)).expect("push");
        w.finish().expect("finish");
        assert_eq!(file_names(&dir), ["core-00000.safetensors", "dataset.json", "notes.txt"]);
        assert_eq!(Dataset::open(&dir).expect("open").num_episodes(), 1);

        let msg = err_string(DatasetWriter::create(&dir, spec()));
        assert!(msg.contains("already contains a dataset"), "{msg}");
        let msg = err_string(Dataset::open(tmp.path().join("missing")));
        assert!(msg.contains("does not exist"), "{msg}");
    }

    #[test]
    #[allow(clippy::reversed_empty_ranges)] // backwards ranges are the point here
    fn bad_reads_are_errors() {
        let (_tmp, dir) = tmp_dataset();
        let ds = Dataset::open(&dir).expect("open");
        let msg = err_string(ds.read_f32("actions", 2, 0..5));
        assert!(
            msg.contains(
                "field 'actions' steps 0..5 out of range for episode 2 (valid steps 0..4)"
            ),
            "{msg}"
        );
        assert!(ds.read_f32("actions", 2, 3..1).is_err());
        assert!(ds.read_u8_padded("images", 2, 5..4, Pad::Zeros).is_err());
        let msg = err_string(ds.read_f32("actions", 7, 0..1));
        assert!(msg.contains("episode 7 out of range"), "{msg}");
        let msg = err_string(ds.read_f32("images", 0, 0..1));
        assert!(msg.contains("field 'images' is u8, not f32"), "{msg}");
        let msg = err_string(ds.read_f32("goal", 0, 0..1));
        assert!(msg.contains("field 'goal' is per-episode"), "{msg}");
        let msg = err_string(ds.read_episode_f32("nope", 0));
        assert!(msg.contains("field 'nope' does not exist"), "{msg}");
        let mut out = vec![1.0];
        assert!(ds.extend_f32("actions", 1, 0..2, Pad::None, &mut out).is_err());
        assert_eq!(out, [1.0], "out unchanged on error");
    }
}
