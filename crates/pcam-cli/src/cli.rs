//! Command-line definitions (clap derive).

use std::path::PathBuf;
use std::str::FromStr;

use clap::{Args, Parser, Subcommand, ValueEnum};
use pcam_core::{MatchMap, Precision, Preset, RefineMethod, RotationSearch, Units};

/// `core_values!(T)`: the parser of a setting the core defines, from the core type `T`'s `ALL`,
/// `name` and `description` (see [`value_parser`]).
macro_rules! core_values {
    ($t:ident) => {
        value_parser($t::ALL, $t::name, $t::description)
    };
}

#[derive(Parser, Debug)]
#[command(
    name = "pcam",
    version,
    about = "PCAM rigid point-cloud registration (Cao, Puy, Boulch, Marlet, ICCV 2021)",
    long_about = "PCAM rigid point-cloud registration (Cao, Puy, Boulch, Marlet, ICCV 2021).\n\n\
        Every transform is target_from_source: p_target = R p_source + t, written as a row-major \
        4x4 matrix [R t; 0 0 0 1].\n\n\
        Point clouds: .ply, .xyz/.txt/.pts/.csv, .npy, .pcd, KITTI .bin, .off, .obj.\n\n\
        The model: --model PATH or NAME (a released model fetched by `pcam models fetch`), else \
        the environment variable PCAM_MODEL, else the model embedded at build time \
        (models/pcam-default.safetensors, when it existed)."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Worker threads for the computation (default: all cores).
    #[arg(long, global = true, value_name = "T")]
    pub threads: Option<usize>,
    /// No progress bar, no warnings, and (with -o) no copy of the result on stdout.
    #[arg(long, short = 'q', global = true)]
    pub quiet: bool,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Register SOURCE onto TARGET: print (and with -o write) target_from_source.
    Register(RegisterArgs),
    /// Register every pair of a pair list (TSV or 3DMatch gt.log) into DIR/<name>.json.
    Batch(BatchArgs),
    /// Score a batch directory against ground truth: RE / TE and registration recall.
    Eval(EvalArgs),
    /// The authors' released models: list, fetch (download and convert), convert a checkpoint.
    #[command(subcommand)]
    Models(ModelsCommand),
}

#[derive(Subcommand, Debug)]
pub enum ModelsCommand {
    /// The released models, the bundled one, and which are in the local cache.
    List,
    /// Download the release archive, convert the named models and keep them in the cache
    /// (PCAM_HOME, else the platform's cache folder). NAME: a released model, or `all`.
    Fetch(FetchArgs),
    /// Convert a torch checkpoint (.pth: torch's zip or legacy format, a training checkpoint
    /// or a bare state dict) to safetensors, without torch. The pickle is parsed, never run.
    Convert(ConvertArgs),
}

#[derive(Args, Debug)]
pub struct FetchArgs {
    /// Released model names (see `pcam models list`), or `all`.
    #[arg(required = true, value_name = "NAME")]
    pub names: Vec<String>,
    /// Where the archive is: an http(s) URL, a file:// URL or a local path.
    /// Default: env PCAM_RELEASE_URL, else the authors' GitHub release.
    #[arg(long, value_name = "URL")]
    pub url: Option<String>,
    /// Convert again models that are already in the cache.
    #[arg(long)]
    pub force: bool,
}

#[derive(Args, Debug)]
pub struct ConvertArgs {
    /// The checkpoint (check_point_last.pth of the release, or any PCAM state dict).
    pub checkpoint: PathBuf,
    /// The safetensors file to write (atomically).
    #[arg(short = 'o', long = "output", value_name = "OUT.safetensors")]
    pub output: PathBuf,
    /// The released configuration to record as the model's input convention: a released
    /// model's name (e.g. 3dmatch-soft), auto (from the released folder names in the path) or
    /// none.
    #[arg(long, value_name = "NAME", default_value = "auto")]
    pub config: String,
}

#[derive(Args, Debug)]
pub struct RegisterArgs {
    /// The cloud that is moved.
    pub source: PathBuf,
    /// The cloud that stays fixed.
    pub target: PathBuf,
    /// Write the result here, atomically: the full JSON record (the 4x4 matrix alone with
    /// --format txt).
    #[arg(short = 'o', long = "output", value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// What stdout shows. -o gets the full JSON record with every format but txt.
    #[arg(long, value_enum, default_value_t = Format::Auto)]
    pub format: Format,
    /// Write the full-resolution source moved into the target frame (.ply, .xyz/.txt or .npy).
    #[arg(long, value_name = "OUT")]
    pub transformed: Option<PathBuf>,
    /// Write the matches: source xyz, matched xyz, raw weight, normalised weight
    /// (.npy: N x 8 float64; anything else: TSV with a header).
    #[arg(long, value_name = "FILE")]
    pub save_matches: Option<PathBuf>,
    /// Draw the clouds before / after registration and the 256 most confident matches, in a top
    /// view (top row: the two main axes of the target) and a side view (bottom row: main and
    /// third axis). Columns: before, after, matches. Target blue, source orange; match lines go
    /// from red (least confident) to green. Each panel has a title; a footer holds the legend,
    /// the fitness (and its distance) and the reliability verdict with its reasons.
    #[arg(long, value_name = "OUT.png")]
    pub plot: Option<PathBuf>,
    #[command(flatten)]
    pub pipeline: PipelineArgs,
}

/// `pcam register --format`: what stdout shows.
#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// The summary on a terminal, the JSON record when stdout is piped or redirected.
    Auto,
    /// The 4x4, the fitness, the reliability verdict with its reasons, and the time.
    Summary,
    /// The full JSON record.
    Json,
    /// The 4x4 row-major matrix alone, one row per line (in -o too).
    Txt,
}

/// Options of the registration pipeline, shared by `register` and `batch`.
#[derive(Args, Debug, Clone)]
pub struct PipelineArgs {
    /// Model weights: a safetensors file, or a released model's name (3dmatch-soft, kitti-sparse,
    /// …: see `pcam models list`; fetched into the cache by `pcam models fetch NAME`).
    /// Default: env PCAM_MODEL, else the embedded model.
    #[arg(long, value_name = "PATH|NAME")]
    pub model: Option<PathBuf>,
    /// Start from a released configuration (spec §13); explicit options override it.
    #[arg(long, value_name = "NAME", value_parser = core_values!(Preset))]
    pub config: Option<Preset>,
    /// How the attention becomes one match per source point. Default: the model's own (its
    /// metadata), soft otherwise.
    #[arg(long, value_name = "MAP", value_parser = core_values!(MatchMap))]
    pub map: Option<MatchMap>,
    /// Confidence threshold φ (strict >); "none" disables it. Default: none.
    #[arg(long, value_name = "PHI", allow_negative_numbers = true)]
    pub threshold: Option<Maybe<f64>>,
    /// Keep only the N most confident matches; "none" keeps all. Default: none.
    #[arg(long, value_name = "N")]
    pub top: Option<Maybe<usize>>,
    /// Voxel size: one point kept per occupied voxel before sampling; "none" disables it.
    /// Default: none.
    #[arg(long, value_name = "V", allow_negative_numbers = true)]
    pub voxel: Option<Maybe<f64>>,
    /// Seeded random sample size after voxelisation; 0 keeps all points. Default: the model's
    /// convention, else 4096.
    #[arg(long, value_name = "N")]
    pub num_points: Option<usize>,
    /// Units of the sizes given to the network (--voxel among them). Default: the model's
    /// convention, else metric.
    #[arg(long, value_name = "UNITS", value_parser = core_values!(Units))]
    pub units: Option<Units>,
    /// Rotation hypotheses, one network pass each, the best candidate kept by a score that needs
    /// no ground truth. Default: auto.
    #[arg(long, value_name = "MODE", value_parser = core_values!(RotationSearch))]
    pub rotation_search: Option<RotationSearch>,
    /// Arithmetic of the network's large products (FKAConv kernels and projections, attention
    /// score tiles and exchanges). Default: f32.
    #[arg(long, value_name = "PRECISION", value_parser = core_values!(Precision))]
    pub precision: Option<Precision>,
    /// The fine stage after the search's ICP: point-to-plane ICP on the input clouds at distances
    /// halving down to their own point spacing, then the pose's information matrix and
    /// standard deviations (the record's `fine`). It runs on the search path with ICP only.
    /// Default: on.
    #[arg(long, value_enum, value_name = "ON|OFF")]
    pub fine: Option<OnOff>,
    /// Each cloud's sensor sits at its origin (LiDAR sweeps, depth frames, fragments in their
    /// first camera's frame): the verdict also flags a pose that puts either cloud in the free
    /// space the other's sensor saw (the record's `free_space_violation`). Not for object scans
    /// in a shared frame or centred clouds. On by default when both files are KITTI `.bin`
    /// scans, whose format places the sensor there.
    #[arg(long, overrides_with = "no_sensors_at_origin")]
    pub sensors_at_origin: bool,
    /// The sensors are not at the clouds' origins, even for KITTI `.bin` files.
    #[arg(long, overrides_with = "sensors_at_origin")]
    pub no_sensors_at_origin: bool,
    /// Register the pair the other way round too (the target onto the source) and flag a pose
    /// the two directions disagree on (the record's `search.reverse_check`); when they agree, an
    /// ambiguity stands down. For clouds in any frame, at the cost of a second search.
    #[arg(long)]
    pub reverse_check: bool,
    /// Centre each cloud on its own mean first (3DMatch test protocol); undone on the result.
    #[arg(long, overrides_with = "no_center")]
    pub center: bool,
    /// Do not centre (overrides a --config that centres).
    #[arg(long, overrides_with = "center")]
    pub no_center: bool,
    /// Refinement after the network pose. Default: icp-plane with a model that carries an input
    /// convention, else none.
    #[arg(long, value_name = "METHOD", value_parser = core_values!(RefineMethod))]
    pub refine: Option<RefineMethod>,
    /// Maximum ICP correspondence distance. Default: from the sampling density (2 × the voxel in
    /// input units), else 2 % of the target's bounding-box diagonal.
    #[arg(long, value_name = "D", allow_negative_numbers = true)]
    pub icp_distance: Option<f64>,
    /// Distance for the reported fitness / inlier RMSE (Open3D definitions). Default: 1.5 × the
    /// sampling spacing with a convention or a rotation search; else the ICP distance, else
    /// 2·voxel, else 1 % of the target's bounding-box diagonal.
    #[arg(long, value_name = "D", allow_negative_numbers = true)]
    pub fitness_distance: Option<f64>,
    /// Fall back to RANSAC on the matched pairs when the confidence mass (Σ of the thresholded
    /// weights BEFORE L1 normalisation) is below W; "none" disables it. The released code
    /// compares the normalised sum (≤ 1), so with its W = 930 it always fell back (spec §14.7);
    /// pcam implements the intent. Default: none.
    #[arg(long, value_name = "W", allow_negative_numbers = true)]
    pub safeguard: Option<Maybe<f64>>,
    /// Seed of the random sampling and of RANSAC.
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Refuse input clouds with more points than this (memory guard).
    #[arg(long, value_name = "N", default_value_t = 50_000_000)]
    pub max_points: usize,
    /// What runs the network: native (pcam's engine) or onnx (ONNX Runtime on a graph exported
    /// from the same weights with `python -m pcam_train.export_onnx`; only in builds with the
    /// `onnx` feature, see docs/onnx.md). Everything else is the same for both.
    #[arg(long, value_enum, default_value_t = BackendArg::Native)]
    pub backend: BackendArg,
    /// The ONNX graph for --backend onnx. Default: env PCAM_ONNX_MODEL.
    #[arg(long, value_name = "FILE")]
    pub onnx_model: Option<PathBuf>,
    /// ONNX Runtime execution provider for --backend onnx: cpu, cuda or cuda:N (GPU N; needs
    /// an ONNX Runtime built with CUDA, e.g. the onnxruntime-gpu wheel's library).
    #[arg(long, value_name = "P", default_value = "cpu")]
    pub onnx_provider: String,
    /// The ONNX Runtime shared library (libonnxruntime.so*). Default: env ORT_DYLIB_PATH, else
    /// libonnxruntime.so on the loader path.
    #[arg(long, value_name = "PATH")]
    pub onnx_library: Option<PathBuf>,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum OnOff {
    On,
    Off,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum BackendArg {
    Native,
    Onnx,
}

#[derive(Args, Debug)]
pub struct BatchArgs {
    /// Pair list: a TSV with a header naming at least `source` and `target` (paths relative to
    /// the TSV's folder, or absolute), optionally `gt` (16 numbers, row-major target_from_source)
    /// and `name`; or a 3DMatch gt.log (entry `i j N` + 4x4 T, P_i ≈ T·P_j: source = fragment
    /// j, target = fragment i, T taken as the ground truth).
    pub pairs: PathBuf,
    /// Output folder: DIR/<name>.json per pair and DIR/summary.json.
    #[arg(long, value_name = "DIR")]
    pub out_dir: PathBuf,
    /// Folder of the cloud_bin_*.ply fragments of a gt.log. Default: the gt.log's folder.
    #[arg(long, value_name = "DIR")]
    pub fragments: Option<PathBuf>,
    /// Pairs run at once. 1 (default): one pair at a time on all threads; J > 1: J pairs at a
    /// time, each on threads/J threads (single-threaded by default when J ≥ the core count).
    #[arg(long, value_name = "J", default_value_t = 1)]
    pub jobs: usize,
    /// Recompute pairs whose JSON already exists and is valid (default: skip them).
    #[arg(long)]
    pub force: bool,
    #[command(flatten)]
    pub pipeline: PipelineArgs,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// A `pcam batch` output folder.
    pub dir: PathBuf,
    /// Ground truth instead of the `gt` of each pair JSON: a TSV (name and/or source, target,
    /// plus gt), a 3DMatch gt.log, or a KITTI poses file (see --gt-format).
    #[arg(long, value_name = "FILE")]
    pub gt: Option<PathBuf>,
    /// Format of --gt. auto: .log is a gt.log, a file of 12-number lines is KITTI poses,
    /// anything else a TSV.
    #[arg(long, value_enum, default_value_t = GtFormat::Auto)]
    pub gt_format: GtFormat,
    /// KITTI: pair list, one pair per line: `source_frame target_frame` (optionally a header
    /// `name source target` and tab-separated rows). Default: the frame numbers in the file
    /// names of each pair's clouds (e.g. 000123.bin).
    #[arg(long, value_name = "FILE")]
    pub kitti_pairs: Option<PathBuf>,
    /// KITTI: calibration file with the velodyne-to-camera `Tr:` line; the poses are camera
    /// poses, so the GT becomes Tr⁻¹ · P_tgt⁻¹ · P_src · Tr. Default: poses used as they are.
    #[arg(long, value_name = "FILE")]
    pub kitti_calib: Option<PathBuf>,
    /// Rotation threshold of the recall, degrees (strict <).
    #[arg(long, value_name = "DEG", default_value_t = 15.0)]
    pub rot: f64,
    /// Translation threshold of the recall, in the clouds' unit (strict <).
    #[arg(long, value_name = "M", default_value_t = 0.3)]
    pub trans: f64,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum GtFormat {
    Auto,
    Tsv,
    Gtlog,
    Kitti,
}

/// A setting the core defines: its values (`ALL`), each one's name and one-line description in
/// `--help`, parsed by the core's `FromStr`. The CLI keeps no copy of the list.
fn value_parser<T>(
    all: impl IntoIterator<Item = T>,
    name: fn(T) -> &'static str,
    description: fn(T) -> &'static str,
) -> impl clap::builder::TypedValueParser<Value = T>
where
    T: Copy + FromStr + Send + Sync + 'static,
    T::Err: Into<Box<dyn std::error::Error + Send + Sync + 'static>>,
{
    use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};

    PossibleValuesParser::new(
        all.into_iter()
            .map(|v| PossibleValue::new(name(v)).help(description(v))),
    )
    .try_map(|name| name.parse::<T>())
}

/// A value that may also be given as `none` (or `off`) to switch a setting off.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Maybe<T>(pub Option<T>);

impl<T: FromStr> FromStr for Maybe<T>
where
    T::Err: std::fmt::Display,
{
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "none" | "off" => Ok(Maybe(None)),
            t => t
                .parse::<T>()
                .map(|v| Maybe(Some(v)))
                .map_err(|e| format!("{e} (or 'none')")),
        }
    }
}
