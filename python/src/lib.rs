//! `td3fd._native`: the simulator, its expert and demonstration files for Python. The Gymnasium
//! classes in `python/td3fd/` wrap these; users import `td3fd`, not this module.
//!
//! - [`NativeEnv`]: one environment (a built-in world or a scene file): `reset(seed)`,
//!   `step(action)`, `render()`, the expert's action for the current state.
//! - [`NativeVecEnv`]: many environments stepped in Rust with the GIL released, observations
//!   as stacked arrays, resetting each one the step after it ends (Gymnasium's next-step
//!   autoreset).
//! - [`load_demos`]: a demonstration file, validated, as NumPy arrays.
//!
//! Nothing from Python can panic the process: bad arguments are `ValueError`s naming them.

use std::path::PathBuf;
use std::sync::Arc;

use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use sim::{
    ACTION_DIM, Action, DEPTH_HEIGHT, DEPTH_WIDTH, Env, EnvConfig, EpisodeOutcome, Expert, ExpertConfig, Observation, Policy, STATE_DIM, World, WorldKind,
};

/// The world a `world` / `scene` pair names: a scene file when given, else a built-in world.
fn world_of(world: &str, world_seed: u64, scene: Option<PathBuf>) -> PyResult<Arc<World>> {
    match scene {
        Some(path) => World::load(&path).map(Arc::new).map_err(|e| PyValueError::new_err(e.to_string())),
        None => {
            let kind: WorldKind = world.parse().map_err(|e| PyValueError::new_err(format!("world: {e}")))?;
            Ok(Arc::new(World::generate(kind, world_seed)))
        }
    }
}

/// The environment's configuration: the default, with `max_steps` and the domain randomisation
/// `randomisation` names (a JSON object of `sim::Randomisation`'s fields) when given.
fn env_config(max_steps: Option<u32>, randomisation: Option<&str>) -> PyResult<EnvConfig> {
    let mut config = EnvConfig::default();
    if let Some(json) = randomisation {
        let r: sim::Randomisation = serde_json::from_str(json).map_err(|e| PyValueError::new_err(format!("randomisation: {e}")))?;
        r.validate(config.takeoff_altitude).map_err(|e| PyValueError::new_err(format!("randomisation: {e}")))?;
        config.randomisation = r;
    }
    if let Some(steps) = max_steps {
        if steps == 0 {
            return Err(PyValueError::new_err("max_steps: must be at least 1"));
        }
        config.max_steps = steps;
    }
    Ok(config)
}

fn action_of(values: &[f32]) -> PyResult<Action> {
    let action: Action = values.try_into().map_err(|_| PyValueError::new_err(format!("action: {} entries, expected {ACTION_DIM}", values.len())))?;
    if let Some(bad) = action.iter().find(|a| !a.is_finite()) {
        return Err(PyValueError::new_err(format!("action: {bad} is not a finite number")));
    }
    Ok(action)
}

fn outcome_name(outcome: Option<EpisodeOutcome>) -> Option<&'static str> {
    outcome.map(|o| match o {
        EpisodeOutcome::Success => "success",
        EpisodeOutcome::Crash => "crash",
        EpisodeOutcome::Timeout => "timeout",
    })
}

fn depth_array<'py>(py: Python<'py>, depth: &[u8]) -> PyResult<Bound<'py, PyArray2<u8>>> {
    PyArray1::from_slice(py, depth).reshape([DEPTH_HEIGHT, DEPTH_WIDTH])
}

/// One simulated UAV in one world.
#[pyclass(module = "td3fd._native", name = "Env")]
pub struct NativeEnv {
    env: Env,
    expert: Expert,
    observation: Option<Observation>,
    done: bool,
}

impl NativeEnv {
    fn observation(&self) -> PyResult<&Observation> {
        self.observation.as_ref().ok_or_else(|| PyRuntimeError::new_err("call reset() first"))
    }
}

#[pymethods]
impl NativeEnv {
    /// A built-in world (`world1`, `world2`, `rocks`, `neighborhood`, `forest`, `walls`, `poles`) generated from
    /// `world_seed`, or the scene file `scene`; `max_steps` overrides the step limit;
    /// `randomisation` (JSON: `depth_noise`, `depth_dropout`, `takeoff_offset`,
    /// `takeoff_altitude_spread`, `goal_distance_spread`) randomises every episode.
    #[new]
    #[pyo3(signature = (world = "world1", world_seed = 0, scene = None, max_steps = None, randomisation = None))]
    fn new(world: &str, world_seed: u64, scene: Option<PathBuf>, max_steps: Option<u32>, randomisation: Option<&str>) -> PyResult<Self> {
        let env = Env::new(world_of(world, world_seed, scene)?, env_config(max_steps, randomisation)?);
        Ok(NativeEnv { env, expert: Expert::new(ExpertConfig::default()), observation: None, done: true })
    }

    /// Starts an episode from `seed`: `(depth u8[80, 100], state f32[6])`.
    fn reset<'py>(&mut self, py: Python<'py>, seed: u64) -> PyResult<(Bound<'py, PyArray2<u8>>, Bound<'py, PyArray1<f32>>)> {
        let observation = self.env.reset(seed);
        self.expert.reset(&self.env);
        self.done = false;
        let out = (depth_array(py, &observation.depth)?, PyArray1::from_slice(py, &observation.state));
        self.observation = Some(observation);
        Ok(out)
    }

    /// One control period: `(depth, state, reward, terminated, truncated, info)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: Vec<f32>,
    ) -> PyResult<(Bound<'py, PyArray2<u8>>, Bound<'py, PyArray1<f32>>, f64, bool, bool, Bound<'py, PyDict>)> {
        let action = action_of(&action)?;
        if self.done {
            return Err(PyRuntimeError::new_err("the episode is over (or never began): call reset() first"));
        }
        let r = self.env.step(&action);
        self.done = r.terminated || r.truncated;
        let info = PyDict::new(py);
        info.set_item("outcome", outcome_name(r.info.outcome))?;
        info.set_item("distance_to_goal", r.info.distance_to_goal)?;
        info.set_item("path_length", r.info.path_length)?;
        info.set_item("steps", r.info.steps)?;
        let out =
            (depth_array(py, &r.observation.depth)?, PyArray1::from_slice(py, &r.observation.state), f64::from(r.reward), r.terminated, r.truncated, info);
        self.observation = Some(r.observation);
        Ok(out)
    }

    /// The current depth image, u8[80, 100] (255 = the camera's far limit or beyond).
    fn render<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<u8>>> {
        depth_array(py, &self.observation()?.depth)
    }

    /// The expert planner's action for the current state (it sees the world, not only the image).
    fn expert_action(&mut self) -> PyResult<Vec<f32>> {
        if self.done {
            return Err(PyRuntimeError::new_err("the episode is over (or never began): call reset() first"));
        }
        let observation = self.observation()?.clone();
        Ok(self.expert.act(&self.env, &observation).to_vec())
    }

    /// The step limit of an episode.
    #[getter]
    fn max_steps(&self) -> u32 {
        self.env.config().max_steps
    }

    /// The world's name.
    #[getter]
    fn world(&self) -> String {
        self.env.world().name().to_string()
    }

    /// The current episode's goal, metres (x, y, z).
    #[getter]
    fn goal(&self) -> [f32; 3] {
        let g = self.env.goal();
        [g.x, g.y, g.z]
    }
}

/// `n` environments stepped together in Rust with the GIL released, spread over the machine's
/// cores (`threads`), each reset the step after its episode ends, from the next seed of its own
/// sequence.
#[pyclass(module = "td3fd._native", name = "VecEnv")]
pub struct NativeVecEnv {
    slots: Vec<Slot>,
    threads: usize,
    started: bool,
}

/// One environment of a [`NativeVecEnv`] and what its next step needs.
struct Slot {
    env: Env,
    /// Ended on the last step: reset on the next.
    ended: bool,
    seed: u64,
    /// The last step's results.
    observation: Option<Observation>,
    reward: f64,
    terminated: bool,
    truncated: bool,
    outcome: Option<EpisodeOutcome>,
}

impl Slot {
    fn reset(&mut self, seed: u64) {
        self.seed = seed;
        self.observation = Some(self.env.reset(seed));
        (self.ended, self.reward, self.terminated, self.truncated, self.outcome) = (false, 0.0, false, false, None);
    }

    /// One step with `action`, or the reset of an episode that ended on the last one (from the
    /// seed `stride` on).
    fn step(&mut self, action: &Action, stride: u64) {
        if self.ended {
            self.reset(self.seed.wrapping_add(stride));
            return;
        }
        let r = self.env.step(action);
        self.ended = r.terminated || r.truncated;
        (self.reward, self.terminated, self.truncated, self.outcome) = (f64::from(r.reward), r.terminated, r.truncated, r.info.outcome);
        self.observation = Some(r.observation);
    }
}

impl NativeVecEnv {
    /// Runs `f` on every slot (with its index), the slots split over the threads.
    fn each(&mut self, f: impl Fn(usize, &mut Slot) + Sync) {
        let chunk = self.slots.len().div_ceil(self.threads);
        if self.threads <= 1 {
            self.slots.iter_mut().enumerate().for_each(|(k, s)| f(k, s));
            return;
        }
        std::thread::scope(|scope| {
            for (c, slots) in self.slots.chunks_mut(chunk).enumerate() {
                let f = &f;
                scope.spawn(move || slots.iter_mut().enumerate().for_each(|(k, s)| f(c * chunk + k, s)));
            }
        });
    }

    fn stacked<'py>(&self, py: Python<'py>) -> PyResult<Stacked<'py>> {
        let n = self.slots.len();
        let observations = || self.slots.iter().map(|s| s.observation.as_ref().expect("reset before any step"));
        let depth: Vec<u8> = observations().flat_map(|o| o.depth.iter().copied()).collect();
        let state: Vec<f32> = observations().flat_map(|o| o.state).collect();
        Ok((depth.into_pyarray(py).reshape([n, DEPTH_HEIGHT, DEPTH_WIDTH])?, state.into_pyarray(py).reshape([n, STATE_DIM])?))
    }
}

type Stacked<'py> = (Bound<'py, PyArray3<u8>>, Bound<'py, PyArray2<f32>>);

#[pymethods]
impl NativeVecEnv {
    /// `n` environments of one world (as [`NativeEnv`]'s arguments), stepped on `threads`
    /// threads (default: one per core, at most `n`).
    #[new]
    #[pyo3(signature = (n, world = "world1", world_seed = 0, scene = None, max_steps = None, threads = None, randomisation = None))]
    fn new(
        n: usize,
        world: &str,
        world_seed: u64,
        scene: Option<PathBuf>,
        max_steps: Option<u32>,
        threads: Option<usize>,
        randomisation: Option<&str>,
    ) -> PyResult<Self> {
        if n == 0 {
            return Err(PyValueError::new_err("n: at least one environment"));
        }
        if threads == Some(0) {
            return Err(PyValueError::new_err("threads: at least one"));
        }
        let world = world_of(world, world_seed, scene)?;
        let config = env_config(max_steps, randomisation)?;
        let slot = |_| Slot {
            env: Env::new(world.clone(), config),
            ended: false,
            seed: 0,
            observation: None,
            reward: 0.0,
            terminated: false,
            truncated: false,
            outcome: None,
        };
        let threads = threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |c| c.get())).min(n);
        Ok(NativeVecEnv { slots: (0..n).map(slot).collect(), threads, started: false })
    }

    /// Environments.
    #[getter]
    fn num_envs(&self) -> usize {
        self.slots.len()
    }

    /// Threads the environments are stepped on.
    #[getter]
    fn threads(&self) -> usize {
        self.threads
    }

    /// Resets every environment, environment `k` from `seed + k`: `(depth u8[n, 80, 100],
    /// state f32[n, 6])`.
    fn reset<'py>(&mut self, py: Python<'py>, seed: u64) -> PyResult<Stacked<'py>> {
        py.allow_threads(|| self.each(|k, s| s.reset(seed.wrapping_add(k as u64))));
        self.started = true;
        self.stacked(py)
    }

    /// Steps every environment with its row of `actions` (f32[n, 3]); one that ended on the
    /// previous step is reset instead (its action ignored, reward 0). Returns `(depth, state,
    /// reward f64[n], terminated bool[n], truncated bool[n], outcome list[str | None])`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<(
        Bound<'py, PyArray3<u8>>,
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
        Vec<Option<&'static str>>,
    )> {
        let n = self.slots.len();
        if !self.started {
            return Err(PyRuntimeError::new_err("call reset() first"));
        }
        let shape = actions.shape();
        if shape != [n, ACTION_DIM] {
            return Err(PyValueError::new_err(format!("actions: shape {shape:?}, expected [{n}, {ACTION_DIM}]")));
        }
        let actions: Vec<Action> = actions.as_array().rows().into_iter().map(|r| action_of(&r.to_vec())).collect::<PyResult<_>>()?;
        py.allow_threads(|| self.each(|k, s| s.step(&actions[k], n as u64)));
        let (depth, state) = self.stacked(py)?;
        let reward: Vec<f64> = self.slots.iter().map(|s| s.reward).collect();
        let terminated: Vec<bool> = self.slots.iter().map(|s| s.terminated).collect();
        let truncated: Vec<bool> = self.slots.iter().map(|s| s.truncated).collect();
        let outcomes = self.slots.iter().map(|s| outcome_name(s.outcome)).collect();
        Ok((depth, state, reward.into_pyarray(py), terminated.into_pyarray(py), truncated.into_pyarray(py), outcomes))
    }
}

/// A demonstration file (`td3fd record-demos`), every transition validated, as NumPy arrays:
/// `depth`, `next_depth` u8[n, 80, 100], `state`, `next_state` f32[n, 6], `action` f32[n, 3],
/// `reward` f32[n], `terminated`, `truncated` bool[n], `episode` u32[n], and `metadata` (dict).
#[pyfunction]
fn load_demos<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let demos = sim::Demonstrations::load(&path).map_err(|e| PyValueError::new_err(e.to_string()))?;
    let t = &demos.transitions;
    let n = t.len();
    let frames = |f: &dyn Fn(&sim::Transition) -> &[u8]| -> PyResult<Bound<'py, PyArray3<u8>>> {
        t.iter().flat_map(|x| f(x).iter().copied()).collect::<Vec<u8>>().into_pyarray(py).reshape([n, DEPTH_HEIGHT, DEPTH_WIDTH])
    };
    let rows = |f: &dyn Fn(&sim::Transition) -> Vec<f32>, width: usize| -> PyResult<Bound<'py, PyArray2<f32>>> {
        t.iter().flat_map(f).collect::<Vec<f32>>().into_pyarray(py).reshape([n, width])
    };
    let out = PyDict::new(py);
    out.set_item("depth", frames(&|x| &x.observation.depth)?)?;
    out.set_item("next_depth", frames(&|x| &x.next_observation.depth)?)?;
    out.set_item("state", rows(&|x| x.observation.state.to_vec(), STATE_DIM)?)?;
    out.set_item("next_state", rows(&|x| x.next_observation.state.to_vec(), STATE_DIM)?)?;
    out.set_item("action", rows(&|x| x.action.to_vec(), ACTION_DIM)?)?;
    out.set_item("reward", t.iter().map(|x| x.reward).collect::<Vec<f32>>().into_pyarray(py))?;
    out.set_item("terminated", t.iter().map(|x| x.terminated).collect::<Vec<bool>>().into_pyarray(py))?;
    out.set_item("truncated", t.iter().map(|x| x.truncated).collect::<Vec<bool>>().into_pyarray(py))?;
    out.set_item("episode", demos.episode.clone().into_pyarray(py))?;
    out.set_item("metadata", demos.metadata.clone())?;
    Ok(out)
}

/// The native module.
/// Writes the policy file `weights` as an ONNX model at `onnx` and its card beside it
/// (`.json`); returns the card as JSON text. `rl_actor_only`: of a mixed (IBRL) policy, the RL
/// actor alone.
#[pyfunction]
#[pyo3(signature = (weights, onnx, rl_actor_only = false))]
fn export_onnx(weights: PathBuf, onnx: PathBuf, rl_actor_only: bool) -> PyResult<String> {
    let flies = if rl_actor_only { policy_onnx::Flies::RlActorOnly } else { policy_onnx::Flies::AsTrained };
    let card = policy_onnx::export_file(&weights, &onnx, flies).map_err(|e| PyValueError::new_err(format!("{e:#}")))?;
    std::fs::read_to_string(&card).map_err(|e| PyValueError::new_err(format!("reading {}: {e}", card.display())))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeEnv>()?;
    m.add_class::<NativeVecEnv>()?;
    m.add_function(wrap_pyfunction!(load_demos, m)?)?;
    m.add_function(wrap_pyfunction!(export_onnx, m)?)?;
    m.add("DEPTH_MAX_RANGE", sim::EnvConfig::default().camera.max_range)?;
    m.add("DEPTH_HEIGHT", DEPTH_HEIGHT)?;
    m.add("DEPTH_WIDTH", DEPTH_WIDTH)?;
    m.add("STATE_DIM", STATE_DIM)?;
    m.add("ACTION_DIM", ACTION_DIM)?;
    Ok(())
}
