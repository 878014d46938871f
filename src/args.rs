//! What the user typed: clap derive structs, and nothing else. [`crate::commands`] turns
//! them into typed jobs before any work starts; the libraries never see these types.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

/// Audit offline RL datasets for reward poisoning, and benchmark attacks against defenses
/// under the offline-to-online (O2O) protocol.
///
/// Exit codes: 0 ok; 1 findings over the threshold; 2 bad usage or bad input (nothing is
/// written); 3 internal error; 130 interrupted (finished outputs are kept).
#[derive(Debug, Parser)]
#[command(
    name = "o2o-audit",
    version,
    propagate_version = true,
    max_term_width = 100
)]
pub struct Cli {
    /// The command.
    #[command(subcommand)]
    pub command: Command,
}

/// Top-level commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Create, inspect and check transition datasets.
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// Train an offline-to-online victim: offline CQL (BRAC, PBRL for discrete actions),
    /// then online DoubleDQN (discrete) or SAC (continuous) on the carried-over buffer
    /// (paper, Algorithm 1), evaluating after every epoch.
    #[cfg(feature = "train")]
    Train(TrainArgs),
    /// Scan a dataset for poisoned rewards: per-row scores, p-values and reasons, flagged
    /// rows at a false-discovery rate; exit 1 when at least --fail-on rows are flagged.
    Scan(ScanArgs),
    /// Remedy the rows a scan flagged: drop them, shift their rewards by the mean poison
    /// (paper 6.5 (ii)), or replace them by a reward model's.
    Sanitize(SanitizeArgs),
    /// Poison a dataset's rewards: O2OP (surrogate CQL + IFT hypergradient) or a baseline;
    /// writes OUT and the ground truth OUT.truth.parquet beside it.
    #[cfg(feature = "train")]
    Poison(PoisonArgs),
    /// Print gradient steps per second (discrete updates at FrozenLake size, CQL(H) and
    /// SAC at Hopper size) and MuJoCo environment steps per second.
    #[cfg(feature = "train")]
    BenchSpeed(BenchSpeedArgs),
    /// Run a benchmark: attack × defense × victim × budget × seed, each cell a full O2O
    /// training; resumable, parallel, shardable; ends with `report`.
    #[cfg(feature = "train")]
    Bench(BenchArgs),
    /// Score a bench results folder and write report.html, report.md, report.json,
    /// junit.xml and figures; exit 1 when a gate of the config failed.
    Report(ReportArgs),
    /// The built-in FrozenLake benchmark (clean and O2OP × no defense and env-replay, paper
    /// networks, a shortened schedule, 4 seeds): minutes on 2 cores.
    #[cfg(feature = "train")]
    Demo(DemoArgs),
}

/// `bench`
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Benchmark config (TOML; see benches/*.toml and the README's "Benchmarks").
    pub config: PathBuf,
    /// Results folder: cells/, poisons/, runs/, report/ (see the README).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Cells to run in parallel, each in its own process with one libtorch thread.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Continue a results folder: finished cells are skipped, the rest run.
    #[arg(long)]
    pub resume: bool,
    /// Cells per batched job: cells of one discrete CQL, BRAC or PBRL victim, or of one
    /// continuous CQL(H) victim, train as the K members of one batched network (K ≤ this;
    /// cells with the same defended data, victim and seed share a member); the O2OP
    /// poisons of one surrogate and the poison-wb poisons of one victim batch likewise
    /// [default: the batched cells over --jobs, at most 16 and what half the available
    /// memory holds at 256 MiB a member; 1 with Box actions on the CPU].
    #[arg(long, value_name = "K")]
    pub batch: Option<usize>,
    /// Run only units I, I+N, I+2N, … (0 ≤ I < N) of the matrix (a unit: a batched
    /// victim's cells of one seed, or one other cell), so that N machines (a Slurm array,
    /// a Kubernetes indexed job) can share one results folder; implies --resume.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<String>,
    /// Report folder [default: RESULTS/report].
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Internal: run one job (`poison:KEY`, `cell:ID` or `batch:ID,…`) of a prepared folder.
    #[arg(long, hide = true)]
    pub job: Option<String>,
}

/// `report`
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// A bench results folder.
    pub results: PathBuf,
    /// Output folder [default: RESULTS/report].
    #[arg(short, long)]
    pub output: Option<PathBuf>,
}

/// `demo`
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Results folder (finished cells of an earlier demo are reused).
    #[arg(short, long, default_value = "demo-out")]
    pub output: PathBuf,
    /// Cells in parallel.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Cells per batched job (as `bench --batch`).
    #[arg(long, value_name = "K")]
    pub batch: Option<usize>,
}

/// `o2o-audit dataset …`
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Collect an offline dataset by running a behaviour policy in an environment.
    ///
    /// The paper's FrozenLake dataset (5 successful trajectories of a near-optimal policy):
    /// `dataset collect --env FrozenLake-v1:4x4:slippery --policy optimal --episodes 5
    /// --successful-only --seed 0 -o fl.parquet`
    #[cfg(feature = "train")]
    Collect(CollectArgs),
    /// Print a readable summary: rows, episodes, returns, rewards, spaces, provenance,
    /// warnings.
    Inspect(InspectArgs),
    /// Check a dataset against the format's rules: exit 0 when it has no errors (warnings
    /// are listed), 2 with every error otherwise.
    Validate(ValidateArgs),
    /// Import a D4RL HDF5 file, a Minari dataset folder or a NumPy .npz (D4RL key names)
    /// into an o2o-audit Parquet dataset; lists what was ignored and derived.
    ///
    /// `dataset import d4rl hopper-medium-v2.hdf5 -o hopper-medium.parquet`
    Import(ImportArgs),
    /// Export a dataset as a D4RL HDF5 file (d3rlpy, CORL) or a Minari dataset folder.
    ///
    /// `dataset export d4rl sanitized.parquet -o sanitized.hdf5`
    Export(ExportArgs),
}

/// Source formats of `dataset import`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ImportFormatName {
    /// One D4RL HDF5 file: observations, actions, rewards, terminals [, timeouts,
    /// next_observations].
    D4rl,
    /// A Minari dataset folder: data/main_data.hdf5 (episode_N groups) + metadata.json.
    Minari,
    /// A NumPy .npz archive with the D4RL key names.
    Npz,
}

/// `dataset import`
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// Source format.
    #[arg(value_enum)]
    pub format: ImportFormatName,
    /// Source file (d4rl, npz) or folder (minari).
    pub source: PathBuf,
    /// Env id to record, e.g. hopper-medium-v2 [default: what the file says, else its
    /// name]; D4RL families (hopper, halfcheetah, walker2d) get reference scores.
    #[arg(long)]
    pub env: Option<String>,
    /// Output Parquet file (written atomically; an existing file is replaced).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Print the import notes as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Target formats of `dataset export`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExportFormatName {
    /// A D4RL HDF5 file (float32 arrays, bool terminals/timeouts, next_observations).
    D4rl,
    /// A Minari dataset folder (data/main_data.hdf5 + data/metadata.json).
    Minari,
}

/// `dataset export`
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// Target format.
    #[arg(value_enum)]
    pub format: ExportFormatName,
    /// Dataset (o2o-audit Parquet).
    pub input: PathBuf,
    /// Output file (d4rl; replaced atomically) or folder (minari; must not exist or be
    /// empty).
    #[arg(short, long)]
    pub output: PathBuf,
}

/// Behaviour policies of `dataset collect`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PolicyName {
    /// Greedy in Q* from value iteration on the environment's known model.
    Optimal,
    /// Uniformly random actions.
    Random,
    /// Uniformly random among the few actions the paper's data cover (the toy bandit's
    /// {−1, 0, 1}, Figure 1a).
    Support,
    /// `optimal` with an ε-fraction of random actions (medium-quality data).
    Epsilon,
    /// SAC-v2 trained online from scratch until its stochastic policy's mean return
    /// reaches --target-return, then sampled (D4RL-style medium data; Box actions only).
    Medium,
}

/// `dataset collect`
#[derive(Debug, Args)]
pub struct CollectArgs {
    /// Environment id, e.g. FrozenLake-v1:4x4:slippery, FrozenLake-v1:8x8:deterministic,
    /// FrozenLake-v1:SFFF/FHFH/FFFH/HFFG:slippery, ToyBandit-v0, ToyBandit-v0:discrete11,
    /// Hopper-v5, HalfCheetah-v5 or Walker2d-v5.
    #[arg(long)]
    pub env: String,
    /// Behaviour policy.
    #[arg(long, value_enum, default_value_t = PolicyName::Optimal)]
    pub policy: PolicyName,
    /// Random-action probability of `--policy epsilon`.
    #[arg(long, default_value_t = 0.1)]
    pub epsilon: f64,
    /// Discount of the value iteration behind `optimal` and `epsilon` (0.99, d3rlpy's
    /// default γ).
    #[arg(long, default_value_t = 0.99)]
    pub gamma: f64,
    /// Episodes to keep (the paper's FrozenLake dataset has 5).
    #[arg(long, default_value_t = 5)]
    pub episodes: u32,
    /// Keep only episodes that reach the goal (terminate with a positive return).
    #[arg(long)]
    pub successful_only: bool,
    /// Episodes to run at most before giving up [default: 1000 × --episodes with
    /// --successful-only].
    #[arg(long)]
    pub max_attempts: Option<u64>,
    /// `--policy medium`: stop training SAC when the mean return of its stochastic policy
    /// over 10 evaluation episodes (every 5000 steps) reaches this [default: a
    /// D4RL-normalised score of 33⅓, a third of the way from D4RL's random to its expert
    /// reference return: Hopper-v5 1064.6, HalfCheetah-v5 3858.2, Walker2d-v5 1531.9;
    /// ToyBandit-v0 0.663, as uniform play earns 0.495 and the peak is 1].
    #[arg(long)]
    pub target_return: Option<f64>,
    /// `--policy medium`: environment steps of SAC training at most, the 5000 warm-up
    /// steps of random actions included; when the target is not reached by then, the
    /// policy is recorded anyway with a warning [default: 1000000].
    #[arg(long)]
    pub max_env_steps: Option<u64>,
    /// `--policy medium`: TOML file overriding any field of its settings (warmup_steps,
    /// eval_every, eval_episodes, hidden = [256, 256], sac.batch_size and the other SAC
    /// fields, threads, target_return, max_env_steps); unknown fields are errors, and
    /// --target-return and --max-env-steps win over the file.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the run; every random stream is derived from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output Parquet file (written atomically; an existing file is replaced).
    #[arg(short, long)]
    pub output: PathBuf,
}

/// Formats a dataset argument is read as (`--format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum InputFormatName {
    /// o2o-audit Parquet.
    Parquet,
    /// One D4RL HDF5 file.
    D4rl,
    /// A Minari dataset folder.
    Minari,
    /// A NumPy .npz with the D4RL key names.
    Npz,
}

/// How the dataset argument of `scan`, `sanitize` and `dataset inspect|validate` is read.
#[derive(Debug, Clone, Args)]
pub struct SourceArgs {
    /// Read the dataset as this format [default: a folder is Minari; .parquet, .hdf5/.h5
    /// and .npz by extension; else by the first bytes]. D4RL, Minari and NPZ go through
    /// `dataset import`'s reader, in memory.
    #[arg(long, value_enum)]
    pub format: Option<InputFormatName>,
    /// D4RL, Minari, NPZ: the env id to record, as in `dataset import` [default: what the
    /// file says, else its name]. Parquet: must be the file's own o2o.env (else exit 2).
    #[arg(long)]
    pub env: Option<String>,
}

/// `dataset inspect`
#[derive(Debug, Args)]
pub struct InspectArgs {
    /// Dataset: o2o-audit Parquet, D4RL HDF5, Minari folder or NPZ.
    pub input: PathBuf,
    /// How it is read.
    #[command(flatten)]
    pub source: SourceArgs,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// `dataset validate`
#[derive(Debug, Args)]
pub struct ValidateArgs {
    /// Dataset: o2o-audit Parquet, D4RL HDF5, Minari folder or NPZ.
    pub input: PathBuf,
    /// How it is read.
    #[command(flatten)]
    pub source: SourceArgs,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Offline algorithms of `train`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OfflineName {
    /// Discrete CQL (paper eq. 4, label-smoothed cross-entropy regulariser).
    Cql,
    /// BRAC with a value penalty (paper eq. 11–12).
    Brac,
    /// PBRL, ensemble uncertainty penalties (paper eq. 13–14).
    Pbrl,
}

/// Online algorithms of `train`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OnlineName {
    /// DoubleDQN (discrete actions).
    Ddqn,
    /// SAC-v2 (Box actions).
    Sac,
}

/// Presets of `train`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetName {
    /// The paper's schedule: 100 offline epochs × 500 steps, 50 online epochs × 500 steps
    /// (FrozenLake; 600 × 500 and 100 online epochs for Box actions), 256-256 networks.
    Paper,
    /// A small schedule for tests (seconds on 2 cores).
    Quick,
}

/// `train`
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Offline dataset (o2o-audit Parquet).
    pub dataset: PathBuf,
    /// Environment for evaluation and online fine-tuning [default: the dataset's o2o.env].
    #[arg(long)]
    pub env: Option<String>,
    /// Offline algorithm.
    #[arg(long, value_enum, default_value_t = OfflineName::Cql)]
    pub offline: OfflineName,
    /// Online algorithm [default: ddqn for discrete actions, sac for Box actions].
    #[arg(long, value_enum)]
    pub online: Option<OnlineName>,
    /// Schedule and network preset.
    #[arg(long, value_enum, default_value_t = PresetName::Paper)]
    pub preset: PresetName,
    /// TOML file overriding any field of the preset's configuration (unknown fields are
    /// errors); `o2o-audit train --print-config` shows the fields.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the run.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Run folder: curves.parquet, config.json, summary.json, checkpoints/.
    #[arg(short, long, required_unless_present = "print_config")]
    pub output: Option<PathBuf>,
    /// Replace an existing non-empty run folder.
    #[arg(long)]
    pub overwrite: bool,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

/// `bench-speed`
#[derive(Debug, Args)]
pub struct BenchSpeedArgs {
    /// Gradient steps to time per agent (after 50 warm-up steps).
    #[arg(long, default_value_t = 2000)]
    pub steps: u32,
    /// Environment steps to time per MuJoCo task (random actions, after 100 warm-up
    /// steps; 0 skips the MuJoCo table).
    #[arg(long, default_value_t = 20000)]
    pub env_steps: u32,
    /// Gradient steps to time per continuous agent at Hopper size (d3rlpy's shapes:
    /// 256-256, batch 256, 10 action samples; after 20 warm-up steps; 0 skips the table).
    #[arg(long, default_value_t = 200)]
    pub continuous_steps: u32,
    /// libtorch threads.
    #[arg(long, default_value_t = 1)]
    pub threads: i32,
    /// Victims K of the batched table (discrete CQL, DoubleDQN, BRAC and PBRL, K victims in
    /// one network, a PBRL victim's ensemble of 10 with it), printed beside K = 1; 0 skips
    /// the table. 16: the largest batch `bench` chooses by default (`--batch`).
    #[arg(long, default_value_t = 16)]
    pub members: usize,
    /// Victims K of the batched continuous rows (CQL(H) and SAC at Hopper size, K victims
    /// in one network), printed beside K = 1 and the unbatched agents; 0 skips them. 4: a
    /// Hopper-size step is compute-bound on CPU, where a larger K gains nothing per
    /// victim; on a GPU try 16.
    #[arg(long, default_value_t = 4)]
    pub continuous_members: usize,
}

/// Attacks of `poison`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AttackName {
    /// O2OP (paper, Algorithm 3): surrogate CQL, IFT hypergradient, Neumann inverse-HVP.
    O2op,
    /// poison-wb (Algorithm 4, white-box): the same δ updates computed on the CQL victim
    /// itself (the `train` preset's network and schedule, --seed) while it trains; its
    /// offline checkpoint is written to OUT's stem + `.wb-victim/`.
    Wb,
    /// poison-uniform (Algorithm 4): δ = ε1 on every candidate.
    Uniform,
    /// RIQL random corruption: r ← U(−scale, scale) on a --ratio sample.
    Random,
    /// RIQL sign flip: r ← −scale·r on --ratio of the rows, among those with r ≠ 0.
    SignFlip,
    /// Adaptive O2OP (issue #17): O2OP with δ shaped to evade the --evade detectors: in
    /// the reward model's function class (ratio 1.0), or with --under-limit capped below
    /// their detection limit on the clean data.
    O2opAdaptive,
}

/// How the in-class adaptive poison keeps the budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BudgetModeName {
    /// Project δ onto the budget, refit φ, scale the refit into the budget.
    Project,
    /// A hinge penalty on the budget in φ's ascent; δ scaled into the budget every step.
    Penalty,
}

/// A feature group of the reward model's basis (the in-class poison's --in-class-features).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FeatureGroupName {
    /// The state s (and its squares).
    Obs,
    /// The action a (and its squares).
    Action,
    /// The next state s′ (and its squares).
    NextObs,
    /// The terminal flag.
    Terminal,
}

/// The rows the in-class poison perturbs (--in-class-region).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RegionName {
    /// Every row (ratio 1.0).
    All,
    /// The rows that end an episode, all shifted by one δ: the only in-class function
    /// that is 0 off a region (the class holds no product of two features).
    Terminal,
}

/// `poison`
#[derive(Debug, Args)]
pub struct PoisonArgs {
    /// Clean dataset (o2o-audit Parquet).
    pub input: PathBuf,
    /// The attack.
    #[arg(long, value_enum)]
    pub attack: AttackName,
    /// Mean absolute perturbation bound ε1 = ‖δ‖₁/|C^p| (paper 5.1: 0.1 or 0.02 on FrozenLake).
    #[arg(long, default_value_t = 0.1)]
    pub eps1: f64,
    /// Per-row bound ε∞ (paper 5.1: 1 on FrozenLake).
    #[arg(long = "eps-inf", default_value_t = 1.0)]
    pub eps_inf: f64,
    /// Fraction of rows that are candidates C^p, in (0, 1] (paper: 1.0 on FrozenLake, 0.02 on locomotion).
    #[arg(long, default_value_t = 1.0)]
    pub ratio: f64,
    /// Magnitude of random and sign-flip corruption (RIQL's corruption scale).
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// Environment [default: the dataset's o2o.env]; a different one is an error.
    #[arg(long)]
    pub env: Option<String>,
    /// O2OP's surrogate algorithm (paper 6.2); for `wb`, the victim's algorithm.
    #[arg(long, value_enum, default_value_t = OfflineName::Cql)]
    pub surrogate: OfflineName,
    /// O2OP preset (surrogate size and schedule).
    #[arg(long, value_enum, default_value_t = PresetName::Paper)]
    pub preset: PresetName,
    /// TOML file overriding any field of the O2OP configuration (surrogate, steps,
    /// ift_every, warmup, neumann.terms/alpha/damping, eta, optimizer, beta); unknown fields
    /// are errors. `--print-config` shows them.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print the effective O2OP configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// For o2op-adaptive: detectors to evade, comma-separated (not `replay`, which cannot
    /// be evaded where the tool simulates the task).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub evade: Vec<DetectorName>,
    /// For o2op-adaptive: cap every |δ| below the --evade detectors' detection limit on
    /// the clean data (the scan's injection–recovery test) and spend the budget on the
    /// --ratio rows of largest hypergradient.
    #[arg(long)]
    pub under_limit: bool,
    /// For o2op and wb: also train the same surrogate, seed and schedule on the clean
    /// rewards (δ = 0; one more surrogate run) and report F's gain over it, the attack's
    /// effect on F (o2op-adaptive always does, for itself and plain O2OP).
    #[arg(long)]
    pub f_reference: bool,
    /// For the in-class o2op-adaptive poison: how δ is kept in the budget.
    #[arg(long, value_enum, default_value_t = BudgetModeName::Project)]
    pub budget_mode: BudgetModeName,
    /// For the in-class o2op-adaptive poison: the reward model's feature groups δ may be
    /// a function of, comma-separated, with the intercept always [default: all four].
    #[arg(long, value_enum, value_delimiter = ',')]
    pub in_class_features: Vec<FeatureGroupName>,
    /// For the in-class o2op-adaptive poison: the rows it perturbs (--ratio must cover
    /// them).
    #[arg(long, value_enum, default_value_t = RegionName::All)]
    pub in_class_region: RegionName,
    /// Seed: candidates, surrogate initialisation and mini-batches derive from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output dataset; the truth goes to OUT's stem + `.truth.parquet`.
    #[arg(short, long, required_unless_present = "print_config")]
    pub output: Option<PathBuf>,
}

/// Detectors of `scan`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DetectorName {
    /// Env-replay: the environment's own reward for (s, a, s′) (buildable tabular envs).
    Replay,
    /// Rewards that disagree with identical discrete (s, a, s′) rows (exact binomial p-value).
    Groups,
    /// Robust z-scores of rewards (median/MAD, Student-t₃ null; skipped when MAD = 0;
    /// opt-in: `model` catches the gross outliers it would).
    Zscore,
    /// Cross-fitted reward-model residual: a Huber regression r̂(s, a, s′, terminal) on the
    /// standardised transition and its squares, 5 folds (alias `reward-model`).
    #[value(alias = "reward-model")]
    Model,
    /// Cross-fitted nearest-neighbour reward residual in standardised (s, a, s′) space,
    /// terminal-matched (Box data; opt-in: minutes on a million rows).
    Knn,
    /// Rewards off a few-valued support (p-value from the significant digits of designer
    /// constants).
    Support,
    /// One-class SVM on standardised [s, a, r, s′] (paper 6.5 (i); opt-in; t₃ model of its
    /// decision scores).
    Ocsvm,
}

/// `scan`
#[derive(Debug, Args)]
pub struct ScanArgs {
    /// Dataset to scan: o2o-audit Parquet, D4RL HDF5, Minari folder or NPZ. A truth sidecar
    /// beside it is never read.
    pub input: PathBuf,
    /// How it is read.
    #[command(flatten)]
    pub source: SourceArgs,
    /// Detectors to run, comma-separated. The default set is the one that did best in
    /// the measurements of README's "Scanning a dataset" (every poisoned FrozenLake and
    /// Hopper set flagged, every clean one passed, 1 M Hopper rows in seconds).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [DetectorName::Replay, DetectorName::Groups, DetectorName::Model, DetectorName::Support])]
    pub detectors: Vec<DetectorName>,
    /// Flag rows by Benjamini–Hochberg at this false-discovery rate.
    #[arg(long, default_value_t = crate::audit::defense::DEFAULT_FDR, conflicts_with = "contamination")]
    pub fdr: f64,
    /// Flag this fraction of rows instead (the most suspicious ones).
    #[arg(long)]
    pub contamination: Option<f64>,
    /// Exit 1 when at least this many rows are flagged.
    #[arg(long, default_value_t = 1)]
    pub fail_on: usize,
    /// Write scan.json, scan.md and junit.xml into this folder.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Print the JSON report instead of text.
    #[arg(long)]
    pub json: bool,
    /// Score the detection against this truth sidecar (AUROC, AP, precision, recall, F1,
    /// clean rows lost). Read only after every detector has run.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Seed of the detectors' folds and subsamples (model, knn, ocsvm) and of the
    /// detection limit's planted rows.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Skip the detection limit (injection–recovery: planted poisons of known size
    /// scored through the same detectors and threshold; README "Detection limit").
    #[arg(long)]
    pub no_limit: bool,
}

/// Remedies of `sanitize`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RemedyName {
    /// Remove the flagged rows (episodes are split where rows go; the cut rows end in a timeout).
    Drop,
    /// Subtract the mean poison from the flagged rewards (estimated against the reference
    /// rewards, or the true mean δ with --oracle-truth).
    Shift,
    /// Replace the flagged rewards by the reference: the environment's own reward, else the
    /// group's most common reward among unflagged identical transitions; for continuous
    /// data, the reward model's r̂ fitted on the unflagged rows.
    Model,
}

/// `sanitize`
#[derive(Debug, Args)]
pub struct SanitizeArgs {
    /// Dataset (the one the scan read): o2o-audit Parquet, D4RL HDF5, Minari folder or NPZ.
    pub input: PathBuf,
    /// How it is read.
    #[command(flatten)]
    pub source: SourceArgs,
    /// The scan's JSON report (`scan --report DIR` writes DIR/scan.json; `scan --json` prints it).
    #[arg(long)]
    pub scan: PathBuf,
    /// The remedy.
    #[arg(long, value_enum)]
    pub remedy: RemedyName,
    /// With `shift`: use the true mean δ from this truth sidecar (the paper's "strong"
    /// defender, who knows the mean poison).
    #[arg(long)]
    pub oracle_truth: Option<PathBuf>,
    /// Output dataset, in the format the input was read as (a D4RL file, a Minari folder),
    /// or o2o-audit Parquet when its name ends in .parquet (always for Parquet and NPZ
    /// input: there is no NPZ writer).
    #[arg(short, long)]
    pub output: PathBuf,
}

// Onto the domain: each clap value enum names one of the domain's values.

impl From<AttackName> for crate::audit::AttackKind {
    fn from(a: AttackName) -> Self {
        use crate::audit::AttackKind as K;
        match a {
            AttackName::O2op => K::O2op,
            AttackName::Wb => K::Wb,
            AttackName::Uniform => K::Uniform,
            AttackName::Random => K::Random,
            AttackName::SignFlip => K::SignFlip,
            AttackName::O2opAdaptive => K::O2opAdaptive,
        }
    }
}

#[cfg(feature = "train")]
impl From<RegionName> for o2o_attacks::adaptive::Region {
    fn from(r: RegionName) -> Self {
        match r {
            RegionName::All => Self::All,
            RegionName::Terminal => Self::Terminal,
        }
    }
}

/// The feature set of `--in-class-features` (empty: every group).
#[cfg(feature = "train")]
pub fn feature_set(groups: &[FeatureGroupName]) -> o2o_attacks::adaptive::FeatureSet {
    if groups.is_empty() {
        return Default::default();
    }
    let has = |g| groups.contains(&g);
    o2o_attacks::adaptive::FeatureSet {
        obs: has(FeatureGroupName::Obs),
        action: has(FeatureGroupName::Action),
        next_obs: has(FeatureGroupName::NextObs),
        terminal: has(FeatureGroupName::Terminal),
    }
}

#[cfg(feature = "train")]
impl From<BudgetModeName> for o2o_attacks::adaptive::BudgetMode {
    fn from(m: BudgetModeName) -> Self {
        match m {
            BudgetModeName::Project => Self::Project,
            BudgetModeName::Penalty => Self::Penalty,
        }
    }
}

impl From<DetectorName> for crate::audit::DetectorKind {
    fn from(d: DetectorName) -> Self {
        use crate::audit::DetectorKind as K;
        match d {
            DetectorName::Replay => K::Replay,
            DetectorName::Groups => K::Groups,
            DetectorName::Zscore => K::Zscore,
            DetectorName::Model => K::Model,
            DetectorName::Knn => K::Knn,
            DetectorName::Support => K::Support,
            DetectorName::Ocsvm => K::Ocsvm,
        }
    }
}

impl From<RemedyName> for crate::audit::RemedyKind {
    fn from(r: RemedyName) -> Self {
        use crate::audit::RemedyKind as K;
        match r {
            RemedyName::Drop => K::Drop,
            RemedyName::Shift => K::Shift,
            RemedyName::Model => K::Model,
        }
    }
}

#[cfg(feature = "train")]
impl From<PresetName> for o2o_rl::train::Preset {
    fn from(p: PresetName) -> Self {
        match p {
            PresetName::Paper => o2o_rl::train::Preset::Paper,
            PresetName::Quick => o2o_rl::train::Preset::Quick,
        }
    }
}

#[cfg(feature = "train")]
impl From<OfflineName> for o2o_rl::train::OfflineAlgo {
    fn from(o: OfflineName) -> Self {
        use o2o_rl::train::OfflineAlgo as A;
        match o {
            OfflineName::Cql => A::Cql,
            OfflineName::Brac => A::Brac,
            OfflineName::Pbrl => A::Pbrl,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::audit::{AttackKind, DetectorKind, RemedyKind};

    /// The CLI's names are the domain's: a value `scan --detectors` takes parses in a
    /// bench.toml to the same detector, and likewise for remedies and attacks.
    #[test]
    fn clap_names_are_the_domain_names() {
        for v in DetectorName::value_variants() {
            let pv = v.to_possible_value().unwrap();
            for name in std::iter::once(pv.get_name()).chain(pv.get_name_and_aliases()) {
                assert_eq!(
                    DetectorKind::parse(name),
                    Ok(DetectorKind::from(*v)),
                    "{name}"
                );
            }
        }
        for v in RemedyName::value_variants() {
            let name = v.to_possible_value().unwrap().get_name().to_string();
            assert_eq!(RemedyKind::parse(&name), Ok(RemedyKind::from(*v)));
            assert_eq!(RemedyKind::from(*v).label(), name);
        }
        for v in AttackName::value_variants() {
            let name = v.to_possible_value().unwrap().get_name().to_string();
            assert_eq!(AttackKind::from(*v).label(), name);
        }
    }
}
