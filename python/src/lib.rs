//! `micelle._micelle`, the Python package's extension module: a thin layer over
//! `micelle-sim` as the `micelle` binary is (docs/python.md). Arrays cross as
//! numpy arrays, results as the library's serialised structs (dicts that
//! `micelle/__init__.py` wraps), errors as the CLI's one-line messages in
//! `ValueError`, `OSError` (with its errno) or `micelle.SimulationError`.
//! Everything that takes long (a step, a rollout, an evaluation, a mesh, a data
//! set) runs without holding Python's lock.

use micelle_io::record::{self, Frame, NdArray};
use micelle_learn::bf16::Precision;
use micelle_learn::micelle_net::Rk2Form;
use micelle_sim::dfsph::DfsphRun;
use micelle_sim::generate::{DataSpec, Dataset};
use micelle_sim::pbf::PbfRun;
use micelle_sim::rollout::Quiet;
use micelle_sim::stepper::{StepError, Stepper};
use micelle_sim::surface::SurfaceParams;
use micelle_sim::{LearnedOptions, Model, SimError, SolverKind, SolverSpec, Start};
use numpy::ndarray::Array2;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArrayDescrMethods, PyArrayMethods, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyBytes, PyDict, PyList, PyString, PyTuple};
use std::error::Error;
use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard, TryLockError};
use std::time::Instant;

pyo3::create_exception!(
    _micelle,
    SimulationError,
    PyRuntimeError,
    "A step failed: the rollout exploded or the solver gave up. The simulator keeps the last good frame."
);

/// An array of a dtype micelle does not read: `micelle.DTypeError`, defined in
/// Python as both a `TypeError` and a `ValueError` (it is bad input of the wrong
/// type); a plain `TypeError` where the package is not importable.
fn dtype_err(py: Python<'_>, msg: String) -> PyErr {
    match py
        .import("micelle")
        .and_then(|m| m.getattr("DTypeError"))
        .and_then(|t| Ok(t.cast_into::<pyo3::types::PyType>()?))
    {
        Ok(t) => PyErr::from_type(t, msg),
        Err(_) => PyTypeError::new_err(msg),
    }
}

/// The system's error under `e`, if a file could not be read or written: the
/// chain of sources, and the variants that hold one without naming it their
/// source (so that the CLI's joined chain does not repeat it).
fn io_cause<'a>(e: &'a (dyn Error + 'static)) -> Option<&'a std::io::Error> {
    let mut cur = Some(e);
    while let Some(x) = cur {
        if let Some(io) = x.downcast_ref::<std::io::Error>() {
            return Some(io);
        }
        let next: Option<&(dyn Error + 'static)> = if let Some(s) = x.downcast_ref::<SimError>() {
            match s {
                SimError::File { error, .. } => return Some(error),
                SimError::Io(e) => Some(e),
                SimError::Learn(e) => Some(e),
                SimError::Record(e) => Some(e),
                SimError::Scene(e) => Some(e),
                SimError::Mesh(e) => Some(e),
                _ => x.source(),
            }
        } else if let Some(i) = x.downcast_ref::<micelle_io::IoError>() {
            match i {
                micelle_io::IoError::File { error, .. } => return Some(error),
                micelle_io::IoError::InFile { error, .. } => Some(error.as_ref()),
                micelle_io::IoError::Record(e) => Some(e),
                _ => x.source(),
            }
        } else if let Some(l) = x.downcast_ref::<micelle_learn::LearnError>() {
            match l {
                micelle_learn::LearnError::Io { error, .. } => return Some(error),
                micelle_learn::LearnError::InFile { error, .. } => Some(error.as_ref()),
                _ => x.source(),
            }
        } else {
            x.source()
        };
        cur = next;
    }
    None
}

/// `e` as a Python exception: `OSError` (with its errno, so that a missing file
/// is a `FileNotFoundError`) where a file could not be read or written,
/// `ValueError` for everything else the library refuses.
fn py_err(e: impl Error + 'static) -> PyErr {
    let msg = e.to_string();
    match io_cause(&e) {
        Some(io) => match io.raw_os_error() {
            Some(code) => PyOSError::new_err((code, msg)),
            None => PyOSError::new_err(msg),
        },
        None => PyValueError::new_err(msg),
    }
}

fn step_err(e: StepError) -> PyErr {
    SimulationError::new_err(e.to_string())
}

fn value_err(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// A serialised library result as Python objects (dicts, lists, floats, ints,
/// strings, None: a NaN is None, as in the CLI's JSON).
fn to_py<'py>(py: Python<'py>, v: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    use serde_json::Value;
    Ok(match v {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => PyBool::new(py, *b).to_owned().into_any(),
        Value::Number(n) => match (n.as_i64(), n.as_u64()) {
            (Some(i), _) if !n.is_f64() => i.into_pyobject(py)?.into_any(),
            (_, Some(u)) if !n.is_f64() => u.into_pyobject(py)?.into_any(),
            _ => n.as_f64().unwrap_or(f64::NAN).into_pyobject(py)?.into_any(),
        },
        Value::String(s) => PyString::new(py, s).into_any(),
        Value::Array(a) => {
            let items = a
                .iter()
                .map(|x| to_py(py, x))
                .collect::<PyResult<Vec<_>>>()?;
            PyList::new(py, items)?.into_any()
        }
        Value::Object(o) => {
            let d = PyDict::new(py);
            for (k, x) in o {
                d.set_item(k, to_py(py, x)?)?;
            }
            d.into_any()
        }
    })
}

fn serialised<'py>(py: Python<'py>, v: &impl serde::Serialize) -> PyResult<Bound<'py, PyAny>> {
    let value = serde_json::to_value(v).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    to_py(py, &value)
}

/// An (N, 3) array of points as the library's flat rows, read in one pass:
/// straight from the buffer of a C-contiguous float32 array, element by element
/// from a strided one; float64 converted in that same pass; any other dtype
/// refused ([`dtype_err`]), as is another shape.
fn points(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<[f32; 3]>> {
    fn check_shape(name: &str, shape: &[usize]) -> PyResult<()> {
        if shape.len() != 2 || shape[1] != 3 {
            return Err(value_err(format!(
                "{name}: an array of shape (N, 3) is needed, not {shape:?}"
            )));
        }
        Ok(())
    }
    if let Ok(a) = obj.cast::<PyArray2<f32>>() {
        let a = a.readonly();
        check_shape(name, a.shape())?;
        return Ok(match a.as_slice() {
            Ok(flat) => flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            Err(_) => a
                .as_array()
                .rows()
                .into_iter()
                .map(|r| [r[0], r[1], r[2]])
                .collect(),
        });
    }
    if let Ok(a) = obj.cast::<PyArray2<f64>>() {
        let a = a.readonly();
        check_shape(name, a.shape())?;
        let c = |x: f64| x as f32;
        return Ok(a
            .as_array()
            .rows()
            .into_iter()
            .map(|r| [c(r[0]), c(r[1]), c(r[2])])
            .collect());
    }
    if let Ok(a) = obj.cast::<PyUntypedArray>() {
        let dtype = a.dtype();
        let kind = dtype.kind() as char;
        if kind == 'f' {
            check_shape(name, a.shape())?;
        }
        return Err(dtype_err(
            obj.py(),
            format!(
                "{name}: float32 or float64 values are needed, not {} (convert explicitly, e.g. .astype(numpy.float32))",
                dtype.str()?
            ),
        ));
    }
    // A sequence (a list of triples): as numpy reads it, once.
    let numpy = obj.py().import("numpy")?;
    match numpy.call_method1("asarray", (obj,)) {
        Ok(a) if a.cast::<PyUntypedArray>().is_ok() => points(name, &a),
        _ => Err(PyTypeError::new_err(format!(
            "{name}: a numpy array of shape (N, 3) is needed, not {}",
            obj.get_type().name()?
        ))),
    }
}

/// Flat rows as an (N, 3) float32 array (the rows copied once, the array
/// owning them).
fn array3<'py>(py: Python<'py>, rows: &[[f32; 3]]) -> Bound<'py, PyArray2<f32>> {
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    Array2::from_shape_vec((rows.len(), 3), flat)
        .expect("N rows of 3 make an (N, 3) array")
        .into_pyarray(py)
}

fn precision(name: &str) -> PyResult<Precision> {
    name.parse::<Precision>().map_err(py_err)
}

fn rk2_form(name: Option<&str>) -> PyResult<Option<Rk2Form>> {
    name.map(|n| match n {
        "gravity" => Ok(Rk2Form::Gravity),
        "paper" => Ok(Rk2Form::Paper),
        "accel" => Ok(Rk2Form::Acceleration),
        other => Err(value_err(format!(
            "rk2_form='{other}': the forms are 'gravity' (the default), 'paper' and 'accel'"
        ))),
    })
    .transpose()
}

/// The rollout options of a learned model, and the options given that the
/// model's architecture would ignore (refused by the callers, as the CLI
/// refuses its flags).
struct Options {
    learned: LearnedOptions,
    micelle_only: Vec<&'static str>,
    /// The NN-RK2 form asked for, with the option's name.
    form: Option<(&'static str, Rk2Form)>,
}

/// The names of the options `given` whose flag is set.
fn named(given: &[(&'static str, bool)]) -> Vec<&'static str> {
    given.iter().filter(|o| o.1).map(|o| o.0).collect()
}

fn options(
    rk2: bool,
    rk2_form_name: Option<&str>,
    relax: usize,
    project: bool,
    precision_name: &str,
    exact_gridding: bool,
) -> PyResult<Options> {
    let form = rk2_form(rk2_form_name)?;
    if !rk2 && (form.is_some() || relax > 0) {
        return Err(value_err("rk2_form and relax act only with rk2=True"));
    }
    let micelle_only = named(&[
        ("rk2", rk2),
        ("rk2_form", form.is_some()),
        ("relax", relax > 0),
        ("exact_gridding", exact_gridding),
    ]);
    Ok(Options {
        learned: LearnedOptions {
            project,
            rk2,
            rk2_form: form.unwrap_or_default(),
            exact_gridding,
            relax_passes: relax,
            precision: precision(precision_name)?,
            ..LearnedOptions::default()
        },
        micelle_only,
        form: form.map(|f| ("rk2_form", f)),
    })
}

/// Where a simulation starts (`Simulator`'s scene arguments).
fn start(
    scene: Option<PathBuf>,
    init: Option<PathBuf>,
    container: &str,
    random: Option<u64>,
    particles: usize,
) -> PyResult<Start> {
    let r = match (scene, init, random) {
        (Some(_), Some(_), _) | (Some(_), _, Some(_)) | (_, Some(_), Some(_)) => {
            return Err(value_err("give one of scene, init and random"));
        }
        (Some(s), None, None) => Start::from_scene_arg(&s, None),
        (None, Some(r), None) => Start::from_record(&r, container, None),
        (None, None, Some(seed)) => {
            if particles == 0 {
                return Err(value_err("particles must be positive"));
            }
            Start::random(
                seed,
                &micelle_core::random_scene::RandomSceneParams {
                    particles,
                    ..Default::default()
                },
            )
        }
        (None, None, None) => Start::default_box(),
    };
    r.map_err(py_err)
}

/// A solver stepping a fluid in its container, frame by frame
/// (`micelle.Simulator`; docs/python.md).
#[pyclass(module = "micelle._micelle", name = "Simulator", frozen, subclass)]
struct PySimulator {
    stepper: Mutex<Stepper>,
    fps: f64,
    solver: &'static str,
}

/// A simulator whose step panicked (a bug): its state is not to be trusted.
fn poisoned() -> PyErr {
    PyRuntimeError::new_err("the simulator failed inside Rust earlier; make a new one")
}

impl PySimulator {
    /// The stepper; while another thread steps it, waiting without Python's
    /// lock, so that the other Python threads run meanwhile.
    fn lock(&self, py: Python<'_>) -> PyResult<MutexGuard<'_, Stepper>> {
        loop {
            match self.stepper.try_lock() {
                Ok(s) => return Ok(s),
                Err(TryLockError::WouldBlock) => py.detach(|| drop(self.stepper.lock())),
                Err(TryLockError::Poisoned(_)) => return Err(poisoned()),
            }
        }
    }

    /// Runs `f` on the stepper without Python's lock.
    fn detached<R: Send>(
        &self,
        py: Python<'_>,
        f: impl FnOnce(&mut Stepper) -> R + Send,
    ) -> PyResult<R> {
        py.detach(|| {
            self.stepper
                .lock()
                .map(|mut s| f(&mut s))
                .map_err(|_| poisoned())
        })
    }
}

#[pymethods]
impl PySimulator {
    #[new]
    #[pyo3(signature = (solver="micelle", *, model=None, scene=None, init=None, container="Box.obj", random=None, particles=6000, rk2=false, rk2_form=None, relax=0, project=false, precision="f32", exact_gridding=false))]
    fn new(
        py: Python<'_>,
        solver: &str,
        model: Option<PathBuf>,
        scene: Option<PathBuf>,
        init: Option<PathBuf>,
        container: &str,
        random: Option<u64>,
        particles: usize,
        rk2: bool,
        rk2_form: Option<&str>,
        relax: usize,
        project: bool,
        precision: &str,
        exact_gridding: bool,
    ) -> PyResult<Self> {
        let kind = SolverKind::parse(solver).ok_or_else(|| {
            let names: Vec<&str> = SolverKind::ALL.iter().map(|k| k.name()).collect();
            value_err(format!(
                "solver='{solver}': the solvers are {}",
                names.join(", ")
            ))
        })?;
        let opts = options(rk2, rk2_form, relax, project, precision, exact_gridding)?;
        let container = container.to_owned();
        py.detach(move || {
            let start = start(scene, init, &container, random, particles)?;
            let spec = match kind {
                SolverKind::Dfsph | SolverKind::Pbf => {
                    let mut given = opts.micelle_only.clone();
                    given.extend(named(&[
                        ("model", model.is_some()),
                        ("project", project),
                        ("precision", opts.learned.precision != Precision::F32),
                    ]));
                    if !given.is_empty() {
                        return Err(value_err(format!(
                            "{} {} no effect on solver='{solver}' (it has no network)",
                            given.join(", "),
                            if given.len() == 1 { "has" } else { "have" }
                        )));
                    }
                    if start.state.is_empty() {
                        return Err(value_err("the scene has no fluid at frame 0"));
                    }
                    if kind == SolverKind::Dfsph {
                        SolverSpec::Dfsph(DfsphRun::default())
                    } else {
                        SolverSpec::Pbf(PbfRun::default())
                    }
                }
                kind => {
                    let path = model
                        .as_deref()
                        .or(kind.shipped_model(&start))
                        .expect("a learned solver has a shipped model");
                    let spec =
                        SolverSpec::learned(kind, Some(path), opts.learned).map_err(py_err)?;
                    if let SolverSpec::Learned { model, .. } = &spec {
                        micelle_sim::model::check_options(
                            model,
                            path,
                            &opts.micelle_only,
                            opts.form,
                        )
                        .map_err(py_err)?;
                    }
                    spec
                }
            };
            // A network's rate is 1 / its f32 frame interval: 50.0000011 for
            // 0.02 s; to the thousandth it is the rate it was trained at.
            let fps = (spec.frame_rate() * 1e3).round() / 1e3;
            let stepper = Stepper::new(spec, start).map_err(py_err)?;
            Ok(PySimulator {
                stepper: Mutex::new(stepper),
                fps,
                solver: kind.name(),
            })
        })
    }

    /// Makes the next frame.
    fn step(&self, py: Python<'_>) -> PyResult<()> {
        self.detached(py, |s| s.step())?.map_err(step_err)
    }

    /// Makes `frames` frames; after each, `callback(self)` if given (a
    /// callback returning False stops the run). Ctrl-C stops it after the
    /// frame under way. Returns the frames made.
    #[pyo3(signature = (frames, callback=None))]
    fn run(
        slf: &Bound<'_, Self>,
        frames: usize,
        callback: Option<Bound<'_, PyAny>>,
    ) -> PyResult<usize> {
        let py = slf.py();
        let me = slf.get();
        for k in 0..frames {
            me.detached(py, |s| s.step())?.map_err(step_err)?;
            py.check_signals()?;
            if let Some(f) = &callback {
                let go = f.call1((slf,))?;
                if !go.is_none() && !go.is_truthy()? {
                    return Ok(k + 1);
                }
            }
        }
        Ok(frames)
    }

    /// Seconds per step of `frames` steps made by Rust alone, back to back:
    /// what `step()` costs without Python (docs/python.md, "Cost of a step").
    fn time_steps(&self, py: Python<'_>, frames: usize) -> PyResult<f64> {
        self.detached(py, |s| {
            let t = Instant::now();
            for _ in 0..frames {
                s.step()?;
            }
            Ok(t.elapsed().as_secs_f64() / frames.max(1) as f64)
        })?
        .map_err(step_err)
    }

    /// Positions (m), an (N, 3) float32 array of their own.
    #[getter]
    fn positions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        Ok(array3(py, &self.lock(py)?.state().pos))
    }

    /// Velocities (m/s), an (N, 3) float32 array of their own.
    #[getter]
    fn velocities<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        Ok(array3(py, &self.lock(py)?.state().vel))
    }

    /// The container's wall particles and their normals, (M, 3) float32 each.
    #[getter]
    fn walls<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        let s = self.lock(py)?;
        let w = &s.start().walls;
        PyTuple::new(py, [array3(py, &w.pos), array3(py, &w.normals)])
    }

    /// Frames made since the start.
    #[getter]
    fn frame(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.lock(py)?.frame())
    }

    /// Simulated seconds since the start.
    #[getter]
    fn time(&self, py: Python<'_>) -> PyResult<f64> {
        Ok(self.lock(py)?.frame() as f64 / self.fps)
    }

    /// Frames per second.
    #[getter]
    fn fps(&self) -> f64 {
        self.fps
    }

    /// The solver's name (`dfsph`, `pbf`, `cconv`, `micelle`).
    #[getter]
    fn solver(&self) -> &'static str {
        self.solver
    }

    /// The solver's label in summaries (`micelle+rk2`, ...).
    #[getter]
    fn label(&self, py: Python<'_>) -> PyResult<String> {
        Ok(self.lock(py)?.label())
    }

    /// The scene's name.
    #[getter]
    fn scene_id(&self, py: Python<'_>) -> PyResult<String> {
        Ok(self.lock(py)?.start().scene_id.clone())
    }

    fn __len__(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.lock(py)?.state().len())
    }

    /// Replaces the fluid: (N, 3) positions and velocities, float32 (read in
    /// place) or float64 (converted once). Refused, with the state unchanged,
    /// for other dtypes or shapes, unequal lengths, or a non-finite value.
    fn set_state(
        &self,
        py: Python<'_>,
        positions: &Bound<'_, PyAny>,
        velocities: &Bound<'_, PyAny>,
    ) -> PyResult<()> {
        let state = micelle_sim::State::new(
            points("positions", positions)?,
            points("velocities", velocities)?,
        );
        self.detached(py, |s| s.set_state(state))?.map_err(py_err)
    }

    /// Sets gravity (m/s², three numbers) for the following steps.
    fn set_gravity(&self, py: Python<'_>, gravity: [f32; 3]) -> PyResult<()> {
        self.lock(py)?.set_gravity(gravity).map_err(py_err)
    }

    /// The plausibility numbers of the current frame (docs/method.md §8.2).
    fn plausibility<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let p = self.detached(py, |s| s.plausibility())?;
        serialised(py, &p)
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let s = self.lock(py)?;
        Ok(format!(
            "<micelle.Simulator {} on {}: {} particles, frame {}>",
            s.label(),
            s.start().scene_id,
            s.state().len(),
            s.frame()
        ))
    }
}

/// A record's frames as dicts of numpy arrays (any array beyond the format's
/// keys in its own dtype and shape).
#[pyfunction]
fn read_record<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyList>> {
    let frames = py.detach(|| record::read_record(&path)).map_err(py_err)?;
    let numpy = py.import("numpy")?;
    let out = PyList::empty(py);
    for f in frames {
        let d = PyDict::new(py);
        if let Some(b) = &f.boundary {
            d.set_item("box", array3(py, &b.pos))?;
            d.set_item("box_normals", array3(py, &b.normals))?;
        }
        d.set_item("frame_id", f.frame_id)?;
        d.set_item("scene_id", &f.scene_id)?;
        d.set_item("pos", array3(py, &f.pos))?;
        d.set_item("vel", array3(py, &f.vel))?;
        for (key, v) in [("m", f.mass), ("viscosity", f.viscosity)] {
            if let Some(v) = v {
                d.set_item(key, PyArray1::from_vec(py, v))?;
            }
        }
        for (key, a) in f.extra {
            // A copy the caller owns, of the file's dtype and shape.
            let array = numpy
                .call_method1("frombuffer", (PyBytes::new(py, &a.data), a.dtype))?
                .call_method1("reshape", (a.shape,))?
                .call_method0("copy")?;
            d.set_item(key, array)?;
        }
        out.append(d)?;
    }
    Ok(out)
}

/// One value per particle (`m`, `viscosity`): float32 or float64 (converted
/// once), of shape (N,); other dtypes and shapes refused, as in [`points`].
fn scalars(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<f32>> {
    let numpy = obj.py().import("numpy")?;
    let a = numpy.call_method1("asarray", (obj,))?;
    let a = a.cast::<PyUntypedArray>()?;
    if a.ndim() != 1 {
        return Err(value_err(format!(
            "{name}: an array of shape (N,) is needed, not {:?}",
            a.shape()
        )));
    }
    if let Ok(a) = a.cast::<PyArray1<f32>>() {
        return Ok(a.readonly().as_array().to_vec());
    }
    if let Ok(a) = a.cast::<PyArray1<f64>>() {
        return Ok(a.readonly().as_array().iter().map(|&x| x as f32).collect());
    }
    Err(dtype_err(
        obj.py(),
        format!(
            "{name}: float32 or float64 values are needed, not {}",
            a.dtype().str()?
        ),
    ))
}

/// Writes frames (dicts as [`read_record`] makes them: the format's keys, any
/// other key an array of its own dtype) as one record file.
#[pyfunction]
fn write_record(
    py: Python<'_>,
    path: PathBuf,
    frames: &Bound<'_, PyList>,
    level: i32,
) -> PyResult<()> {
    let numpy = py.import("numpy")?;
    let mut out = Vec::with_capacity(frames.len());
    for (k, item) in frames.iter().enumerate() {
        let d = item
            .cast::<PyDict>()
            .map_err(|_| PyTypeError::new_err(format!("frame {k}: a dict is needed")))?;
        let get = |key: &str| -> PyResult<Bound<'_, PyAny>> {
            d.get_item(key)?
                .ok_or_else(|| value_err(format!("frame {k}: no '{key}'")))
        };
        let name = |key: &str| format!("frame {k}: {key}");
        let boundary = match (d.get_item("box")?, d.get_item("box_normals")?) {
            (Some(p), Some(n)) => Some(micelle_io::Walls {
                pos: points(&name("box"), &p)?,
                normals: points(&name("box_normals"), &n)?,
            }),
            (None, None) => None,
            _ => {
                return Err(value_err(format!(
                    "frame {k}: 'box' and 'box_normals' go together"
                )));
            }
        };
        let mut f = Frame {
            boundary,
            frame_id: get("frame_id")?.extract()?,
            scene_id: get("scene_id")?.extract()?,
            pos: points(&name("pos"), &get("pos")?)?,
            vel: points(&name("vel"), &get("vel")?)?,
            mass: d
                .get_item("m")?
                .map(|m| scalars(&name("m"), &m))
                .transpose()?,
            viscosity: d
                .get_item("viscosity")?
                .map(|v| scalars(&name("viscosity"), &v))
                .transpose()?,
            extra: Vec::new(),
        };
        if f.pos.len() != f.vel.len() {
            return Err(value_err(format!(
                "frame {k}: {} positions but {} velocities",
                f.pos.len(),
                f.vel.len()
            )));
        }
        for (key, v) in d.iter() {
            let key: String = key.extract()?;
            if record::KNOWN_KEYS.contains(&key.as_str()) {
                continue;
            }
            // Any array, in its own dtype, as C-order bytes.
            let a = numpy.call_method1("asarray", (v,))?;
            let dtype: String = a.getattr("dtype")?.getattr("str")?.extract()?;
            let shape: Vec<usize> = a.getattr("shape")?.extract()?;
            let data: Vec<u8> = a.call_method0("tobytes")?.extract()?;
            f.extra.push((key, NdArray { dtype, shape, data }));
        }
        out.push(f);
    }
    py.detach(|| record::write_record_file(&path, &out, level))
        .map_err(py_err)
}

/// `micelle eval`'s result for a model file on a data folder.
#[pyfunction]
#[pyo3(signature = (model, data, *, rk2=false, rk2_form=None, relax=0, project=false, precision="f32", exact_gridding=false, frame_skip=5, scale=None, scales=false))]
fn evaluate<'py>(
    py: Python<'py>,
    model: PathBuf,
    data: PathBuf,
    rk2: bool,
    rk2_form: Option<&str>,
    relax: usize,
    project: bool,
    precision: &str,
    exact_gridding: bool,
    frame_skip: usize,
    scale: Option<f64>,
    scales: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let opts = options(rk2, rk2_form, relax, project, precision, exact_gridding)?;
    let e = py.detach(|| {
        let m = Model::load(&model).map_err(py_err)?;
        micelle_sim::model::check_options(&m, &model, &opts.micelle_only, opts.form)
            .map_err(py_err)?;
        micelle_sim::eval::evaluate_model(
            &m,
            &model,
            &data,
            &opts.learned,
            frame_skip,
            scale,
            scales,
        )
        .map_err(py_err)
    })?;
    serialised(py, &e)
}

/// The fluid's surface mesh (splashsurf): vertices (V, 3) float32, triangles
/// (T, 3) uint32, and vertex normals (V, 3) or None.
#[pyfunction]
#[pyo3(signature = (positions, *, particle_radius=None, smoothing_length=2.0, cube_size=0.5, iso=0.6, normals=false))]
fn surface<'py>(
    py: Python<'py>,
    positions: &Bound<'py, PyAny>,
    particle_radius: Option<f32>,
    smoothing_length: f32,
    cube_size: f32,
    iso: f32,
    normals: bool,
) -> PyResult<Bound<'py, PyTuple>> {
    let pos = points("positions", positions)?;
    let params = SurfaceParams {
        particle_radius: particle_radius.unwrap_or(SurfaceParams::default().particle_radius),
        smoothing_length,
        cube_size,
        iso,
        normals,
    };
    let mesh = py
        .detach(|| micelle_sim::surface::reconstruct(&pos, &params, true))
        .map_err(py_err)?;
    let triangles: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
    let triangles = Array2::from_shape_vec((mesh.triangles.len(), 3), triangles)
        .expect("T triangles of 3 make a (T, 3) array")
        .into_pyarray(py);
    let normals = if normals {
        array3(py, &mesh.normals).into_any()
    } else {
        py.None().into_bound(py)
    };
    PyTuple::new(
        py,
        [
            array3(py, &mesh.vertices).into_any(),
            triangles.into_any(),
            normals,
        ],
    )
}

/// A ground-truth data set (`micelle generate`), resumable.
#[pyfunction]
#[pyo3(signature = (out, scenes, *, valid=0, seed=1, dataset="6k", frames=None, particles=None))]
fn generate<'py>(
    py: Python<'py>,
    out: PathBuf,
    scenes: usize,
    valid: usize,
    seed: u64,
    dataset: &str,
    frames: Option<usize>,
    particles: Option<usize>,
) -> PyResult<Bound<'py, PyAny>> {
    let dataset = Dataset::parse(dataset).ok_or_else(|| {
        value_err(format!(
            "dataset='{dataset}': the data sets are '6k' and 'dpi-dambreak'"
        ))
    })?;
    let spec = DataSpec {
        dataset,
        out,
        scenes,
        valid,
        seed,
        frames: frames.unwrap_or(dataset.default_frames()),
        particles: particles.unwrap_or(dataset.default_particles()),
    };
    let summary = py
        .detach(|| micelle_sim::generate::generate(&spec, &Quiet))
        .map_err(py_err)?;
    serialised(py, &summary)
}

#[pymodule]
fn _micelle(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PySimulator>()?;
    m.add_function(wrap_pyfunction!(read_record, m)?)?;
    m.add_function(wrap_pyfunction!(write_record, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(surface, m)?)?;
    m.add_function(wrap_pyfunction!(generate, m)?)?;
    m.add("SimulationError", m.py().get_type::<SimulationError>())?;
    m.add("DLF_ZSTD_LEVEL", record::DLF_ZSTD_LEVEL)?;
    Ok(())
}
