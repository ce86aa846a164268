//! The deformation estimator: an ensemble of ONNX models run with tract.
//!
//! A model folder (docs/design.md §8) holds `model.toml` (the card) and one or more ONNX members
//! (`model.onnx`, or `member-0.onnx` …, or the files the card lists). Loading checks the card
//! against every graph — input name, shape and element type, output shape `[1, 5]` — and builds
//! one optimised runnable per member for the card's fixed input shape, with its own reusable
//! state. Estimating runs the members in parallel (one single-threaded worker per member, by
//! default all at once, which BENCHMARKS.md found faster than two at a time) or, with
//! [`Estimator::set_max_parallel`]`(1)`, one after another on the caller's thread (less CPU per
//! frame, more latency: `perception.members_at_once`), de-normalises each
//! output (`value = output · scale + offset`) and returns the mean and the per-parameter standard
//! deviation. A single model instead uses tract's multithreaded matrix products on every core. A
//! NaN or infinite output is an error for that frame, never a value.
//!
//! On AMD Zen 4 (family 25 with AVX-512) tract's 512-bit kernels are slower than its 256-bit ones
//! (Zen 4 runs AVX-512 at half width): DenseNet-121 took 87–113 ms instead of 104–121 ms per
//! member with them off. Unless `TRACT_CPU_ISA` is set (even to nothing), loading a model there
//! turns them off and logs it.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::sync::{Arc, Condvar, Mutex, Once, OnceLock};
use std::thread::JoinHandle;
use std::time::Instant;

use plyfollow_core::{Axis, Deformation, PerAxis, PreprocessParams};
use serde::{Deserialize, Serialize};
use thiserror::Error;
use tracing::info;
use tract_linalg::multithread::Executor;
use tract_onnx::pb;
use tract_onnx::prelude::*;

/// ONNX's element type code of `float`.
const ONNX_FLOAT: i32 = 1;

/// Why a model cannot be loaded or run.
#[derive(Debug, Error)]
pub enum EstimatorError {
    /// A file could not be read.
    #[error("{path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The card is not valid TOML for a model card (unknown field, wrong type, …).
    #[error("{path}")]
    Card {
        /// The card.
        path: PathBuf,
        /// The parser's error, naming the key.
        source: toml::de::Error,
    },
    /// A card value is out of range.
    #[error("{path}: {field}: {problem}")]
    CardValue {
        /// The card.
        path: PathBuf,
        /// The key.
        field: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// A member named by the card (or the default `model.onnx`) does not exist.
    #[error("{path}: missing model member (the card {card} names it)")]
    MissingMember {
        /// The member file.
        path: PathBuf,
        /// The card.
        card: PathBuf,
    },
    /// The file is not an ONNX model tract can read (truncated, not ONNX, unsupported).
    #[error("{path}: not a usable ONNX model")]
    Onnx {
        /// The file.
        path: PathBuf,
        /// tract's error.
        source: TractError,
    },
    /// The graph disagrees with the card.
    #[error("{path}: {field}: the card says {card}, the graph has {graph}")]
    Mismatch {
        /// The ONNX file.
        path: PathBuf,
        /// The card field, e.g. `input.name`.
        field: &'static str,
        /// The card's value.
        card: String,
        /// The graph's value.
        graph: String,
    },
    /// The input has the wrong number of values.
    #[error("input has {found} values, the model takes {expected} ({shape:?})")]
    InputLength {
        /// Values given.
        found: usize,
        /// Values expected.
        expected: usize,
        /// The input shape.
        shape: [usize; 4],
    },
    /// A member gave a NaN or infinite output.
    #[error("{member}: output {axis} is {value}: no estimate for this frame")]
    NonFinite {
        /// The member file.
        member: String,
        /// The output.
        axis: Axis,
        /// Its value.
        value: f32,
    },
    /// tract failed while running a member.
    #[error("{member}: inference failed")]
    Run {
        /// The member file.
        member: String,
        /// tract's error.
        source: TractError,
    },
    /// A member's worker thread could not be started.
    #[error("{member}: cannot start its worker thread")]
    Thread {
        /// The member file.
        member: String,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// A worker thread is gone (it panicked).
    #[error("the worker of {member} stopped")]
    Worker {
        /// The member file.
        member: String,
    },
}

/// The model's input, as the card states it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputCard {
    /// The graph's input name.
    pub name: String,
    /// `[1, 1, height, width]`.
    pub shape: [usize; 4],
    /// Element type: `f32`.
    #[serde(default = "default_dtype")]
    pub dtype: String,
    /// Unit of the input values: `m`.
    #[serde(default = "default_unit")]
    pub unit: String,
}

fn default_dtype() -> String {
    "f32".to_owned()
}

fn default_unit() -> String {
    "m".to_owned()
}

/// The model's output, as the card states it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputCard {
    /// Output order; must be `["x", "y", "z", "ry", "rz"]`.
    pub order: [String; 5],
    /// De-normalisation: `value = output · scale + offset`.
    pub scale: [f64; 5],
    /// De-normalisation offset.
    pub offset: [f64; 5],
}

/// `model.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelCard {
    /// The model's name.
    pub name: String,
    /// What it is, in words.
    #[serde(default)]
    pub description: String,
    /// Member files relative to the folder; empty: `model.onnx`, else `member-0.onnx`, `member-1.onnx`, ….
    #[serde(default)]
    pub members: Vec<String>,
    /// The input.
    pub input: InputCard,
    /// The output.
    pub output: OutputCard,
    /// The preprocessing the model was trained with.
    #[serde(default)]
    pub preprocess: PreprocessParams,
    /// The envelope it was trained on: smallest values.
    #[serde(default)]
    pub envelope_min: Option<Deformation>,
    /// The envelope it was trained on: largest values.
    #[serde(default)]
    pub envelope_max: Option<Deformation>,
    /// The dataset resolution (grid step).
    #[serde(default)]
    pub resolution: Option<PerAxis>,
    /// Measured test errors (free-form tables of numbers).
    #[serde(default)]
    pub test_errors: Option<toml::Table>,
    /// The camera the training frames were taken with: a camera source refuses a camera whose
    /// `CameraInfo` differs (size, intrinsics).
    #[serde(default)]
    pub camera: Option<CameraCard>,
}

/// `[camera]` of a model card: the depth camera's image size and pinhole intrinsics (pixels).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraCard {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl ModelCard {
    /// Reads `DIR/model.toml` (parsed, not yet checked against the members: [`Estimator::load_dir`]
    /// does that).
    pub fn read(dir: &Path) -> Result<ModelCard, EstimatorError> {
        let card_path = dir.join("model.toml");
        let text = std::fs::read_to_string(&card_path).map_err(|source| EstimatorError::Io {
            path: card_path.clone(),
            source,
        })?;
        toml::from_str(&text).map_err(|source| EstimatorError::Card { path: card_path, source })
    }
}

/// One frame's estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct EnsembleEstimate {
    /// Mean over the members.
    pub value: Deformation,
    /// Per-parameter standard deviation over the members (population; 0 for one member).
    pub spread: PerAxis,
    /// Each member's de-normalised output.
    pub members: Vec<Deformation>,
    /// Wall time of the whole estimate, µs.
    pub inference_us: u64,
}

struct Member {
    path: PathBuf,
    plan: Arc<TypedRunnableModel>,
}

struct Worker {
    name: String,
    tx: Option<mpsc::Sender<Arc<Tensor>>>,
    rx: mpsc::Receiver<Result<[f32; 5], EstimatorError>>,
    handle: Option<JoinHandle<()>>,
}

/// Limits how many members run at once.
struct Gate {
    free: Mutex<usize>,
    cv: Condvar,
}

static CPU_TUNING: OnceLock<Option<String>> = OnceLock::new();
static TUNE: Once = Once::new();

/// Whether this CPU is one where tract's AVX-512 kernels are known to be slower (AMD family 25,
/// i.e. Zen 4, which runs 512-bit instructions at half width), from `/proc/cpuinfo`.
fn half_width_avx512() -> bool {
    let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") else {
        return false;
    };
    let field = |name: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_owned())
    };
    let amd = field("vendor_id").is_some_and(|v| v == "AuthenticAMD");
    let zen4 = field("cpu family").is_some_and(|v| v == "25");
    let avx512 = field("flags").is_some_and(|f| f.split_whitespace().any(|x| x == "avx512f"));
    amd && zen4 && avx512
}

/// Applies the CPU tuning once per process, before tract first probes the CPU (see the module
/// docs); returns what was done, if anything.
pub fn cpu_tuning() -> Option<&'static str> {
    TUNE.call_once(|| {
        let done = if std::env::var_os("TRACT_CPU_ISA").is_none() && half_width_avx512() {
            tract_linalg::knobs::TRACT_CPU_ISA.set(Some("-avx512f".to_owned()));
            let what = "AMD Zen 4: tract's AVX-512 kernels off (TRACT_CPU_ISA=-avx512f; set TRACT_CPU_ISA to choose yourself)".to_owned();
            info!("estimator: {what}");
            Some(what)
        } else {
            None
        };
        let _ = CPU_TUNING.set(done);
    });
    CPU_TUNING.get().and_then(|d| d.as_deref())
}

impl Gate {
    fn run<T>(&self, f: impl FnOnce() -> T) -> T {
        {
            let mut n = self.free.lock().unwrap_or_else(|p| p.into_inner());
            while *n == 0 {
                n = self.cv.wait(n).unwrap_or_else(|p| p.into_inner());
            }
            *n -= 1;
        }
        let r = f();
        *self.free.lock().unwrap_or_else(|p| p.into_inner()) += 1;
        self.cv.notify_one();
        r
    }
}

/// A loaded model: its card (absent for a bare ONNX file) and its members.
pub struct Estimator {
    card: Option<ModelCard>,
    gate: Arc<Gate>,
    shape: [usize; 4],
    scale: [f64; 5],
    offset: [f64; 5],
    members: Vec<Member>,
    workers: Vec<Worker>,
    states: Vec<TypedSimpleState>,
    background: Arc<std::sync::atomic::AtomicBool>,
    /// How many members may run at once; 1: one after another on the caller's thread.
    max_parallel: usize,
}

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn read_proto(path: &Path) -> Result<pb::ModelProto, EstimatorError> {
    let bytes = std::fs::read(path).map_err(|source| EstimatorError::Io {
        path: path.to_owned(),
        source,
    })?;
    onnx()
        .proto_model_for_read(&mut bytes.as_slice())
        .map_err(|source| EstimatorError::Onnx {
            path: path.to_owned(),
            source,
        })
}

/// The first graph input that is not an initializer: name, element type, dims (None = symbolic).
fn graph_input(proto: &pb::ModelProto, path: &Path) -> Result<(String, i32, Vec<Option<i64>>), EstimatorError> {
    let graph = proto.graph.as_ref().ok_or_else(|| EstimatorError::Onnx {
        path: path.to_owned(),
        source: TractError::msg("the file holds no graph"),
    })?;
    let inits: std::collections::HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&pb::ValueInfoProto> = graph.input.iter().filter(|i| !inits.contains(i.name.as_str())).collect();
    if inputs.len() != 1 {
        return Err(EstimatorError::Mismatch {
            path: path.to_owned(),
            field: "input",
            card: "one input".into(),
            graph: format!("{} inputs", inputs.len()),
        });
    }
    let input = inputs[0];
    let (elem, dims) = match input.r#type.as_ref().and_then(|t| t.value.as_ref()) {
        Some(pb::type_proto::Value::TensorType(t)) => {
            let dims = t
                .shape
                .as_ref()
                .map(|s| {
                    s.dim
                        .iter()
                        .map(|d| match d.value {
                            Some(pb::tensor_shape_proto::dimension::Value::DimValue(v)) => Some(v),
                            _ => None,
                        })
                        .collect()
                })
                .unwrap_or_default();
            (t.elem_type, dims)
        }
        _ => (0, Vec::new()),
    };
    Ok((input.name.clone(), elem, dims))
}

fn load_member(path: &Path, card: Option<&InputCard>, shape: [usize; 4], threads: usize) -> Result<Member, EstimatorError> {
    if !path.is_file() {
        return Err(EstimatorError::Io {
            path: path.to_owned(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        });
    }
    let proto = read_proto(path)?;
    let (name, elem, dims) = graph_input(&proto, path)?;
    let mismatch = |field, card: String, graph: String| EstimatorError::Mismatch {
        path: path.to_owned(),
        field,
        card,
        graph,
    };
    if let Some(card) = card
        && card.name != name
    {
        return Err(mismatch("input.name", format!("{:?}", card.name), format!("{name:?}")));
    }
    if elem != ONNX_FLOAT {
        return Err(mismatch("input.dtype", "f32".into(), format!("ONNX element type {elem}")));
    }
    let fits = dims.len() == 4 && dims.iter().zip(shape).all(|(d, s)| d.is_none_or(|d| d == s as i64));
    if !fits {
        let graph: Vec<String> = dims.iter().map(|d| d.map_or("?".to_owned(), |v| v.to_string())).collect();
        return Err(mismatch("input.shape", format!("{shape:?}"), format!("[{}]", graph.join(", "))));
    }
    let onnx_err = |source: TractError| EstimatorError::Onnx {
        path: path.to_owned(),
        source,
    };
    let model = onnx()
        .model_for_proto_model(&proto)
        .and_then(|m| m.with_input_fact(0, f32::fact(shape).into()))
        .and_then(|m| m.into_optimized())
        .map_err(onnx_err)?;
    let out = model.output_fact(0).map_err(onnx_err)?;
    if model.outputs.len() != 1 || out.shape.as_concrete() != Some(&[1, 5][..]) || out.datum_type != f32::datum_type() {
        return Err(mismatch(
            "output",
            "one f32 output of shape [1, 5]".into(),
            format!(
                "{} output(s), the first {:?} of {:?}",
                model.outputs.len(),
                out.shape,
                out.datum_type
            ),
        ));
    }
    let options = RunOptions {
        executor: (threads > 1).then(|| Executor::multithread(threads)),
        ..RunOptions::default()
    };
    let plan = model.into_runnable_with_options(&options).map_err(onnx_err)?;
    Ok(Member {
        path: path.to_owned(),
        plan,
    })
}

fn run_member(state: &mut TypedSimpleState, input: &Arc<Tensor>, name: &str) -> Result<[f32; 5], EstimatorError> {
    let run_err = |source: TractError| EstimatorError::Run {
        member: name.to_owned(),
        source,
    };
    let out = state.run(tvec!(TValue::from_const(input.clone()))).map_err(run_err)?;
    let view = out[0].to_plain_array_view::<f32>().map_err(run_err)?;
    let mut v = [0f32; 5];
    for (dst, src) in v.iter_mut().zip(view.iter()) {
        *dst = *src;
    }
    if let Some((i, bad)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(EstimatorError::NonFinite {
            member: name.to_owned(),
            axis: Axis::ALL[i],
            value: *bad,
        });
    }
    Ok(v)
}

impl Estimator {
    /// Loads a model folder: `model.toml` and its members.
    pub fn load_dir(dir: &Path) -> Result<Estimator, EstimatorError> {
        cpu_tuning();
        let card_path = dir.join("model.toml");
        let card = ModelCard::read(dir)?;
        let value = |field, problem: String| EstimatorError::CardValue {
            path: card_path.clone(),
            field,
            problem,
        };
        if card.output.order.iter().map(String::as_str).ne(["x", "y", "z", "ry", "rz"]) {
            return Err(value(
                "output.order",
                format!("{:?} must be [\"x\", \"y\", \"z\", \"ry\", \"rz\"]", card.output.order),
            ));
        }
        if let Some(v) = card.output.scale.iter().chain(&card.output.offset).find(|v| !v.is_finite()) {
            return Err(value("output.scale/offset", format!("{v} is not finite")));
        }
        if let Some((i, v)) = card.output.scale.iter().enumerate().find(|(_, v)| **v <= 0.0) {
            return Err(value(
                "output.scale",
                format!(
                    "{v} for {}: must be > 0 (with it the model could only ever output the offset there; a dataset without range on that axis?)",
                    ["x", "y", "z", "ry", "rz"][i]
                ),
            ));
        }
        if card.input.dtype != "f32" {
            return Err(value("input.dtype", format!("{:?}: only \"f32\" is supported", card.input.dtype)));
        }
        if card.input.unit != "m" {
            return Err(value("input.unit", format!("{:?}: only \"m\" is supported", card.input.unit)));
        }
        let s = card.input.shape;
        if s[0] != 1 || s[1] != 1 || s[2] == 0 || s[3] == 0 {
            return Err(value("input.shape", format!("{s:?} must be [1, 1, height, width]")));
        }
        if (card.preprocess.output_height as usize, card.preprocess.output_width as usize) != (s[2], s[3]) {
            return Err(value(
                "preprocess.output_width/output_height",
                format!(
                    "{}×{} differs from input.shape {}×{}",
                    card.preprocess.output_width, card.preprocess.output_height, s[3], s[2]
                ),
            ));
        }
        let files: Vec<PathBuf> = if !card.members.is_empty() {
            card.members.iter().map(|m| dir.join(m)).collect()
        } else if dir.join("model.onnx").is_file() {
            vec![dir.join("model.onnx")]
        } else {
            let found: Vec<PathBuf> = (0..)
                .map(|i| dir.join(format!("member-{i}.onnx")))
                .take_while(|p| p.is_file())
                .collect();
            if found.is_empty() { vec![dir.join("model.onnx")] } else { found }
        };
        for f in &files {
            if !f.is_file() {
                return Err(EstimatorError::MissingMember {
                    path: f.clone(),
                    card: card_path.clone(),
                });
            }
        }
        // One member: its matrix products on every core; several: one core each.
        let threads = if files.len() == 1 { cores() } else { 1 };
        let members = files
            .iter()
            .map(|f| load_member(f, Some(&card.input), s, threads))
            .collect::<Result<Vec<_>, _>>()?;
        let (scale, offset) = (card.output.scale, card.output.offset);
        Estimator::new(Some(card), s, scale, offset, members)
    }

    /// Loads a bare ONNX file with an explicit input shape; outputs pass through un-normalised.
    pub fn load_bare(path: &Path, shape: [usize; 4]) -> Result<Estimator, EstimatorError> {
        cpu_tuning();
        let member = load_member(path, None, shape, cores())?;
        Estimator::new(None, shape, [1.0; 5], [0.0; 5], vec![member])
    }

    fn new(
        card: Option<ModelCard>,
        shape: [usize; 4],
        scale: [f64; 5],
        offset: [f64; 5],
        members: Vec<Member>,
    ) -> Result<Estimator, EstimatorError> {
        let gate = Arc::new(Gate {
            free: Mutex::new(members.len()),
            cv: Condvar::new(),
        });
        let spawn_err = |m: &Member, source: TractError| EstimatorError::Run {
            member: m.path.display().to_string(),
            source,
        };
        let mut states = Vec::with_capacity(members.len());
        let mut workers = Vec::new();
        let background = Arc::new(std::sync::atomic::AtomicBool::new(false));
        for m in &members {
            states.push(m.plan.spawn().map_err(|e| spawn_err(m, e))?);
        }
        if members.len() > 1 {
            for m in &members {
                let mut state = m.plan.spawn().map_err(|e| spawn_err(m, e))?;
                let (tx, in_rx) = mpsc::channel::<Arc<Tensor>>();
                let (out_tx, rx) = mpsc::channel();
                let name = m.path.display().to_string();
                let gate = gate.clone();
                let worker_name = name.clone();
                let bg = background.clone();
                let handle = std::thread::Builder::new()
                    .name(format!(
                        "estimator-{}",
                        m.path.file_name().map(|f| f.to_string_lossy()).unwrap_or_default()
                    ))
                    .spawn(move || {
                        let mut in_background = false;
                        while let Ok(input) = in_rx.recv() {
                            if !in_background && bg.load(std::sync::atomic::Ordering::Relaxed) {
                                in_background = true;
                                if let Err(e) = crate::sched::background_current_thread() {
                                    tracing::debug!("estimator worker: {e}");
                                }
                            }
                            let r = gate.run(|| run_member(&mut state, &input, &worker_name));
                            if out_tx.send(r).is_err() {
                                break;
                            }
                        }
                    })
                    .map_err(|source| EstimatorError::Thread {
                        member: name.clone(),
                        source,
                    })?;
                workers.push(Worker {
                    name,
                    tx: Some(tx),
                    rx,
                    handle: Some(handle),
                });
            }
        }
        let max_parallel = members.len();
        Ok(Estimator {
            card,
            gate,
            shape,
            scale,
            offset,
            members,
            workers,
            max_parallel,
            background,
            states,
        })
    }

    /// Runs the members' workers in the background from their next estimate on
    /// (`SCHED_BATCH`, lowest nice level: [`crate::sched`]), so a real-time control loop on
    /// the same machine keeps its deadlines; the perception node asks for it.
    pub fn run_in_background(&self) {
        self.background.store(true, std::sync::atomic::Ordering::Relaxed);
    }

    /// Sets how many members may run at once (default: all of them); at least 1. With 1,
    /// [`Estimator::estimate`] runs them one after another on the caller's thread: no hand-off
    /// to the workers, the least CPU per frame (BENCHMARKS.md, "Edge efficiency").
    pub fn set_max_parallel(&mut self, n: usize) {
        self.max_parallel = n.max(1);
        // No estimate runs while we hold `&mut self`: every member is idle.
        *self.gate.free.lock().unwrap_or_else(|p| p.into_inner()) = self.max_parallel;
    }

    /// How many members may run at once ([`Estimator::set_max_parallel`]).
    pub fn max_parallel(&self) -> usize {
        self.max_parallel
    }

    /// The card (absent for a bare ONNX file).
    pub fn card(&self) -> Option<&ModelCard> {
        self.card.as_ref()
    }

    /// The input shape `[1, 1, height, width]`.
    pub fn input_shape(&self) -> [usize; 4] {
        self.shape
    }

    /// Number of members.
    pub fn members(&self) -> usize {
        self.members.len()
    }

    /// The member files.
    pub fn member_paths(&self) -> Vec<PathBuf> {
        self.members.iter().map(|m| m.path.clone()).collect()
    }

    fn tensor(&self, input: &[f32]) -> Result<Arc<Tensor>, EstimatorError> {
        let expected: usize = self.shape.iter().product();
        if input.len() != expected {
            return Err(EstimatorError::InputLength {
                found: input.len(),
                expected,
                shape: self.shape,
            });
        }
        Tensor::from_shape(&self.shape, input)
            .map(Arc::new)
            .map_err(|source| EstimatorError::Run {
                member: "input".into(),
                source,
            })
    }

    fn combine(&self, raw: Vec<[f32; 5]>, started: Instant) -> EnsembleEstimate {
        let members: Vec<Deformation> = raw
            .iter()
            .map(|r| {
                let v: [f64; 5] = core::array::from_fn(|i| f64::from(r[i]) * self.scale[i] + self.offset[i]);
                Deformation::from_array(v)
            })
            .collect();
        let n = members.len() as f64;
        let mean: [f64; 5] = core::array::from_fn(|i| members.iter().map(|m| m.to_array()[i]).sum::<f64>() / n);
        let std: [f64; 5] = core::array::from_fn(|i| (members.iter().map(|m| (m.to_array()[i] - mean[i]).powi(2)).sum::<f64>() / n).sqrt());
        EnsembleEstimate {
            value: Deformation::from_array(mean),
            spread: PerAxis::from_array(std),
            members,
            inference_us: started.elapsed().as_micros() as u64,
        }
    }

    /// Estimates from one preprocessed input (`height · width` metres, row-major), running the
    /// members in parallel, at most [`Estimator::max_parallel`] at once (one after another on
    /// this thread when that is 1).
    pub fn estimate(&mut self, input: &[f32]) -> Result<EnsembleEstimate, EstimatorError> {
        let started = Instant::now();
        let tensor = self.tensor(input)?;
        if self.workers.is_empty() || self.max_parallel == 1 {
            return self.estimate_serial_from(tensor, started);
        }
        let shared = tensor;
        for w in &self.workers {
            let sent = w.tx.as_ref().is_some_and(|tx| tx.send(shared.clone()).is_ok());
            if !sent {
                return Err(EstimatorError::Worker { member: w.name.clone() });
            }
        }
        // Collect every answer (so no stale one is left for the next frame), then report the
        // first error.
        let results: Vec<Result<[f32; 5], EstimatorError>> = self
            .workers
            .iter()
            .map(|w| {
                w.rx.recv()
                    .unwrap_or_else(|_| Err(EstimatorError::Worker { member: w.name.clone() }))
            })
            .collect();
        let raw = results.into_iter().collect::<Result<Vec<_>, _>>()?;
        Ok(self.combine(raw, started))
    }

    /// Member `index` and its state on this thread.
    fn member_state(&mut self, index: usize) -> Result<(&Member, &mut TypedSimpleState), EstimatorError> {
        let n = self.members.len();
        self.members
            .iter()
            .zip(self.states.iter_mut())
            .nth(index)
            .ok_or_else(|| EstimatorError::Worker {
                member: format!("member {index} (the model has {n})"),
            })
    }

    /// Runs member `index` alone on this thread and returns its raw (not de-normalised) output
    /// (for benchmarks).
    pub fn run_member(&mut self, index: usize, input: &[f32]) -> Result<[f32; 5], EstimatorError> {
        let tensor = self.tensor(input)?;
        let (m, state) = self.member_state(index)?;
        run_member(state, &tensor, &m.path.display().to_string())
    }

    /// Runs member `index` `runs` times on this thread with every node of its optimised graph
    /// timed, and returns each node's mean time per run (for `plyfollow bench estimator
    /// --profile`), slowest first: `(node name, operator, ms)`.
    pub fn profile_member(&mut self, index: usize, input: &[f32], runs: usize) -> Result<Vec<(String, String, f64)>, EstimatorError> {
        let tensor = self.tensor(input)?;
        let (m, state) = self.member_state(index)?;
        let mut spent: std::collections::BTreeMap<usize, (String, String, f64)> = std::collections::BTreeMap::new();
        for _ in 0..runs.max(1) {
            state
                .run_plan_with_eval(tvec!(TValue::from_const(tensor.clone())), |ctx, op_state, node, inputs| {
                    let t = Instant::now();
                    let r = tract_onnx::tract_core::plan::eval(ctx, op_state, node, inputs);
                    let e = spent
                        .entry(node.id)
                        .or_insert_with(|| (node.name.clone(), node.op().name().into_owned(), 0.0));
                    e.2 += t.elapsed().as_secs_f64() * 1e3;
                    r
                })
                .map_err(|source| EstimatorError::Run {
                    member: m.path.display().to_string(),
                    source,
                })?;
        }
        let mut rows: Vec<_> = spent.into_values().map(|(n, op, ms)| (n, op, ms / runs.max(1) as f64)).collect();
        rows.sort_by(|a, b| b.2.total_cmp(&a.2));
        Ok(rows)
    }

    /// Estimates running the members one after the other on this thread (for comparisons).
    pub fn estimate_serial(&mut self, input: &[f32]) -> Result<EnsembleEstimate, EstimatorError> {
        let started = Instant::now();
        let tensor = self.tensor(input)?;
        self.estimate_serial_from(tensor, started)
    }

    fn estimate_serial_from(&mut self, tensor: Arc<Tensor>, started: Instant) -> Result<EnsembleEstimate, EstimatorError> {
        let mut raw = Vec::with_capacity(self.members.len());
        for (m, state) in self.members.iter().zip(self.states.iter_mut()) {
            raw.push(run_member(state, &tensor, &m.path.display().to_string())?);
        }
        Ok(self.combine(raw, started))
    }
}

impl Drop for Estimator {
    fn drop(&mut self) {
        for w in &mut self.workers {
            w.tx.take();
        }
        for w in &mut self.workers {
            if let Some(h) = w.handle.take() {
                let _ = h.join();
            }
        }
    }
}
