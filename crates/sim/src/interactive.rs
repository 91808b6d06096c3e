//! A simulation a user drives while it runs (`micelle serve`): one solver
//! stepping one scene frame by frame, and the [`Command`]s that change it between
//! steps — gravity (the container tilted or shaken), a body of fluid dropped in,
//! a sphere pushed through the fluid ([`Obstacle`]), pause, single steps, reset
//! and a switch of solver that carries the fluid over.
//!
//! Nothing here knows about sockets: [`Live::apply`] takes a command and
//! answers in one line, [`Live::advance`] steps, [`Live::stats`] measures.

use crate::dfsph::DfsphRun;
use crate::obstacle::Obstacle;
use crate::pbf::PbfRun;
use crate::plausibility::{Bulk, Plausibility};
use crate::rollout::Quiet;
use crate::simulator::{State, checked_step};
use crate::solver::{SolverKind, SolverSpec};
use crate::{LearnedOptions, Model, SimError, Simulator, Start};
use micelle_core::PARTICLE_RADIUS;
use micelle_dfsph::DfsphParams;
use serde::{Deserialize, Serialize};
use std::cell::Cell;
use std::collections::VecDeque;
use std::time::Instant;

/// Gravity of the scenes (m/s²), what a reset restores.
pub const GRAVITY: [f32; 3] = [0.0, -9.81, 0.0];

/// Largest gravity a user may set (m/s²): a hard shake, not a centrifuge.
pub const MAX_GRAVITY: f32 = 50.0;

/// Fastest a dropped body of fluid may start (m/s): a hard throw, about twice
/// the speed of fluid falling the height of the default box; the networks never
/// saw much faster fluid, and a far faster body explodes the next step.
pub const MAX_EMIT_SPEED: f32 = 10.0;

/// Farthest a pushing sphere moves in one frame (m): it follows the mouse at
/// up to 2.5 m/s, so that a jump of the pointer does not bury it in the fluid.
pub const MAX_PUSH_STEP: f32 = 2.0 * PARTICLE_RADIUS;

/// Frames the step time is averaged over.
const TIMED_FRAMES: usize = 50;

/// What a user can do to a running simulation, as the page sends it: JSON
/// with a `type` (`{"type": "gravity", "value": [0, -9.81, 0]}`).
#[derive(Clone, Debug, PartialEq, Deserialize)]
// The variants without data are empty structs: serde checks a unit variant's
// other fields against nothing, and `{"type": "step", "count": 2}` must fail.
#[serde(tag = "type", rename_all = "lowercase", deny_unknown_fields)]
pub enum Command {
    /// Gravity (m/s²) from the next step on.
    Gravity {
        /// The vector.
        value: [f32; 3],
    },
    /// Stop stepping.
    Pause {},
    /// Step again.
    Resume {},
    /// One frame while paused.
    Step {},
    /// Back to frame 0: the scene's fluid, its gravity, no sphere.
    Reset {},
    /// Another solver from the current frame on.
    Solver {
        /// Which.
        value: SolverKind,
    },
    /// A cube of fluid dropped in (the scene format's fluid lattice, spacing 2r).
    Emit {
        /// Its centre (m); default: the middle of the box, near the top.
        #[serde(default)]
        position: Option<[f32; 3]>,
        /// Its side (m); default 0.3.
        #[serde(default)]
        size: Option<f32>,
        /// Its velocity (m/s); default at rest.
        #[serde(default)]
        velocity: Option<[f32; 3]>,
    },
    /// The pushing sphere follows to `position` (made if there is none, or if
    /// its radius changes).
    Push {
        /// Where the pointer is (m).
        position: [f32; 3],
        /// The sphere's radius (m), within [`crate::obstacle::RADIUS_RANGE`].
        radius: f32,
    },
    /// The pushing sphere is taken out.
    Release {},
}

impl Command {
    /// Parses a message; the error says what was wrong with it.
    pub fn parse(text: &str) -> Result<Command, SimError> {
        serde_json::from_str(text).map_err(|e| SimError::Input(format!("bad message: {e}")))
    }

    /// Its `type` in messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Command::Gravity { .. } => "gravity",
            Command::Pause {} => "pause",
            Command::Resume {} => "resume",
            Command::Step {} => "step",
            Command::Reset {} => "reset",
            Command::Solver { .. } => "solver",
            Command::Emit { .. } => "emit",
            Command::Push { .. } => "push",
            Command::Release {} => "release",
        }
    }
}

/// What a live simulation is started with.
#[derive(Clone, Debug)]
pub struct LiveConfig {
    /// The scene (its frame 0 is what a reset goes back to).
    pub start: Start,
    /// The Micelle net, if one is loaded.
    pub micelle: Option<Model>,
    /// The CConv network, if one is loaded.
    pub cconv: Option<Model>,
    /// Options of both networks (NN-RK2 and projection among them).
    pub options: LearnedOptions,
    /// Most particles a drop of fluid may bring the scene to.
    pub max_particles: usize,
}

impl LiveConfig {
    /// The solvers it can run: DFSPH and PBF always, a network where its model
    /// is loaded.
    pub fn solvers(&self) -> Vec<SolverKind> {
        [
            (self.micelle.is_some(), SolverKind::Micelle),
            (self.cconv.is_some(), SolverKind::Cconv),
            (true, SolverKind::Dfsph),
            (true, SolverKind::Pbf),
        ]
        .into_iter()
        .filter_map(|(loaded, s)| loaded.then_some(s))
        .collect()
    }

    /// The box the particle centres may be in: one particle radius inside the
    /// walls' bounding box.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        self.start.walls.inner_bounds(PARTICLE_RADIUS)
    }
}

/// The numbers a viewer shows: what runs, how fast, and how plausible the
/// current frame is (docs/method.md §8.2).
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct LiveStats {
    /// Frames stepped since the last reset.
    pub frame: usize,
    /// Simulated time (s).
    pub time_s: f64,
    /// The solver's label (`micelle+rk2`, `cconv`, `dfsph`).
    pub solver: String,
    /// Fluid particles.
    pub particles: usize,
    /// Paused.
    pub paused: bool,
    /// Solver time per frame over the last 50 frames (ms).
    pub ms_per_frame: f64,
    /// Kinetic energy per unit mass inside the box (J/kg).
    pub kinetic_energy: f64,
    /// 95th-percentile height above the floor (m).
    pub height_m: f64,
    /// Particles outside the box.
    pub outside: usize,
    /// Gravity (m/s²).
    pub gravity: [f32; 3],
    /// The pushing sphere's centre and radius (m), if there is one.
    pub sphere: Option<([f32; 3], f32)>,
    /// Why the simulation stopped, if it did (the frame and the cause).
    pub error: Option<String>,
}

/// A simulation driven live.
pub struct Live {
    config: LiveConfig,
    kind: SolverKind,
    sim: Box<dyn Simulator>,
    state: State,
    frame: usize,
    gravity: [f32; 3],
    sphere: Option<Obstacle>,
    /// Where the pointer wants the sphere.
    target: Option<[f32; 3]>,
    paused: bool,
    steps_due: usize,
    plausibility: Plausibility,
    step_s: VecDeque<f64>,
    error: Option<String>,
    /// [`LiveConfig::bounds`], kept: every push message is clamped into it.
    bounds: ([f32; 3], [f32; 3]),
    /// Changes whenever the state may have ([`Live::version`]).
    version: u64,
    /// The state's [`Bulk`] numbers and the version they were measured at.
    measured: Cell<Option<(u64, Bulk)>>,
}

impl Live {
    /// `config`'s scene at frame 0 with the solver `kind`.
    pub fn new(config: LiveConfig, kind: SolverKind) -> Result<Live, SimError> {
        let state = config.start.state.clone();
        let bounds = config.bounds();
        let sim = make(&config, kind, &state)?;
        Ok(Live {
            plausibility: Plausibility::new(&config.start.walls),
            config,
            kind,
            sim,
            state,
            frame: 0,
            gravity: GRAVITY,
            sphere: None,
            target: None,
            paused: false,
            steps_due: 0,
            step_s: VecDeque::new(),
            error: None,
            bounds,
            version: 0,
            measured: Cell::new(None),
        })
    }

    /// The current frame.
    pub fn state(&self) -> &State {
        &self.state
    }

    /// The frame index since the last reset.
    pub fn frame(&self) -> usize {
        self.frame
    }

    /// A number that changes whenever the state may have changed (a step, a
    /// reset, a switch of solver, fluid dropped in), so that a caller need not
    /// compare positions to know whether a frame is new.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Whether [`Live::advance`] would step now.
    pub fn wants_step(&self) -> bool {
        (!self.paused || self.steps_due > 0) && self.error.is_none()
    }

    /// Applies `cmd` between two steps and says in one line what it did; an
    /// error changes nothing.
    pub fn apply(&mut self, cmd: Command) -> Result<String, SimError> {
        match cmd {
            Command::Gravity { value } => {
                let g = value.iter().map(|c| c * c).sum::<f32>().sqrt();
                if !g.is_finite() || g > MAX_GRAVITY {
                    return Err(SimError::Input(format!(
                        "gravity {value:?} is not finite or stronger than {MAX_GRAVITY} m/s²"
                    )));
                }
                self.gravity = value;
                self.sim.set_gravity(value);
                Ok(format!("gravity {value:?} m/s²"))
            }
            Command::Pause {} => {
                self.paused = true;
                Ok(format!("paused at frame {}", self.frame))
            }
            Command::Resume {} => {
                self.not_stopped()?;
                self.paused = false;
                Ok("running".into())
            }
            Command::Step {} => {
                if !self.paused {
                    return Err(SimError::Input("step acts only while paused".into()));
                }
                self.not_stopped()?;
                self.steps_due = self.steps_due.saturating_add(1);
                Ok(format!("one step from frame {}", self.frame))
            }
            Command::Reset {} => {
                self.version += 1;
                let state = self.config.start.state.clone();
                self.sim = make(&self.config, self.kind, &state)?;
                self.state = state;
                self.frame = 0;
                self.gravity = GRAVITY;
                self.sphere = None;
                self.target = None;
                self.steps_due = 0;
                self.error = None;
                self.step_s.clear();
                Ok("reset to frame 0".into())
            }
            Command::Solver { value } => {
                // DFSPH refuses particles outside its container (a network may
                // have let some out). They are taken out: put back on the walls
                // they would meet there, two at one corner, and be blown away.
                let mut state = self.state.clone();
                let moved = if value == SolverKind::Dfsph {
                    let (lo, hi) = self.bounds;
                    state.retain(|p| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]))
                } else {
                    0
                };
                let mut sim = make(&self.config, value, &state)?;
                self.version += 1;
                sim.set_gravity(self.gravity);
                sim.set_obstacle(self.sphere.as_ref());
                self.sim = sim;
                self.state = state;
                self.kind = value;
                self.error = None;
                self.step_s.clear();
                Ok(match moved {
                    0 => format!("solver {}", self.sim.label()),
                    k => format!(
                        "solver {} ({k} particles outside the box were taken out)",
                        self.sim.label()
                    ),
                })
            }
            Command::Emit {
                position,
                size,
                velocity,
            } => {
                let vel = velocity.unwrap_or([0.0; 3]);
                let speed = vel.iter().map(|c| c * c).sum::<f32>().sqrt();
                if !speed.is_finite() || speed > MAX_EMIT_SPEED {
                    return Err(SimError::Input(format!(
                        "emit: velocity {vel:?} is not finite or faster than {MAX_EMIT_SPEED} m/s"
                    )));
                }
                let body = self.body(position, size.unwrap_or(0.3))?;
                let v = vec![vel; body.len()];
                self.version += 1;
                self.sim.emit(&mut self.state, &body, &v);
                Ok(format!("dropped {} particles", body.len()))
            }
            Command::Push { position, radius } => {
                let centre = self.clamp_to_box(position)?;
                match &mut self.sphere {
                    Some(o) if o.radius == radius => {}
                    _ => {
                        let o = Obstacle::sphere(centre, radius, PARTICLE_RADIUS)?;
                        self.sim.set_obstacle(Some(&o));
                        self.sphere = Some(o);
                    }
                }
                self.target = Some(centre);
                Ok(format!("sphere of radius {radius} m to {centre:?}"))
            }
            Command::Release {} => {
                self.sphere = None;
                self.target = None;
                self.sim.set_obstacle(None);
                Ok("sphere taken out".into())
            }
        }
    }

    /// Steps one frame if running (or a step is due): the scene's emitters, the
    /// sphere's move toward the pointer, the solver. A failed or exploded step
    /// keeps the frame before it, stops the simulation and names the frame.
    pub fn advance(&mut self) -> Result<bool, SimError> {
        if !self.wants_step() {
            return Ok(false);
        }
        self.steps_due = self.steps_due.saturating_sub(1);
        self.version += 1;
        let k = self.frame + 1;
        if let Some(e) = self.config.start.emitted_at(k) {
            self.sim.emit(&mut self.state, &e.pos, &e.vel);
        }
        self.move_sphere();
        let before = self.state.clone();
        let t = Instant::now();
        let stepped = checked_step(&mut self.sim, &mut self.state);
        let dt = t.elapsed().as_secs_f64();
        if let Err(why) = stepped {
            self.state = before;
            self.sim.restart();
            let msg = format!("frame {k}: {why} (stopped at frame {})", self.frame);
            self.error = Some(msg.clone());
            return Err(SimError::Input(msg));
        }
        if self.step_s.len() == TIMED_FRAMES {
            self.step_s.pop_front();
        }
        self.step_s.push_back(dt);
        self.frame = k;
        Ok(true)
    }

    /// The numbers of the current frame (no neighbour search, and measured
    /// once per state: cheap enough after every command).
    pub fn stats(&self) -> LiveStats {
        let p = match self.measured.get() {
            Some((v, bulk)) if v == self.version => bulk,
            _ => {
                let bulk = self.plausibility.bulk(&self.state.pos, &self.state.vel);
                self.measured.set(Some((self.version, bulk)));
                bulk
            }
        };
        let timed = self.step_s.len().max(1) as f64;
        LiveStats {
            frame: self.frame,
            time_s: self.frame as f64 / micelle_core::FRAME_RATE,
            solver: self.sim.label(),
            particles: self.state.len(),
            paused: self.paused,
            ms_per_frame: 1e3 * self.step_s.iter().sum::<f64>() / timed,
            kinetic_energy: p.kinetic_energy,
            height_m: p.height_m,
            outside: p.outside,
            gravity: self.gravity,
            sphere: self.sphere.as_ref().map(|o| (o.centre, o.radius)),
            error: self.error.clone(),
        }
    }

    /// Refuses to go on after a failed step (only a reset or another solver do).
    fn not_stopped(&self) -> Result<(), SimError> {
        match self.error {
            Some(_) => Err(SimError::Input(
                "the simulation stopped on an error: reset or switch solver".into(),
            )),
            None => Ok(()),
        }
    }

    fn clamp_to_box(&self, p: [f32; 3]) -> Result<[f32; 3], SimError> {
        if !p.iter().all(|c| c.is_finite()) {
            return Err(SimError::Input(format!("position {p:?} is not finite")));
        }
        let (lo, hi) = self.bounds;
        Ok(std::array::from_fn(|a| p[a].clamp(lo[a], hi[a])))
    }

    /// A cube of side `size` on the 2r lattice around `centre` (default: the
    /// middle of the box, its top a particle below the lid), less the lattice
    /// points within 1.8 r of the fluid already there.
    fn body(&self, centre: Option<[f32; 3]>, size: f32) -> Result<Vec<[f32; 3]>, SimError> {
        let (lo, hi) = self.bounds;
        let d = 2.0 * PARTICLE_RADIUS;
        if !(size >= d && size <= (0..3).map(|a| hi[a] - lo[a]).fold(f32::MAX, f32::min)) {
            return Err(SimError::Input(format!(
                "emit: size {size} m must be between one particle spacing ({d} m) and the box"
            )));
        }
        let centre = match centre {
            Some(c) => self.clamp_to_box(c)?,
            None => [
                0.5 * (lo[0] + hi[0]),
                hi[1] - 0.5 * size - d,
                0.5 * (lo[2] + hi[2]),
            ],
        };
        let n = (size / d).floor().max(1.0) as usize;
        let origin = centre.map(|c| c - 0.5 * (n - 1) as f32 * d);
        let lattice: Vec<[f32; 3]> = (0..n * n * n)
            .map(|i| {
                let ijk = [i / (n * n), i / n % n, i % n];
                std::array::from_fn(|a| origin[a] + ijk[a] as f32 * d)
            })
            .filter(|p| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]))
            .collect();
        let near = 0.9 * d;
        let crowded = micelle_core::PointGrid::new(&self.state.pos, near).count_into(
            &lattice,
            micelle_core::neighbors::SearchParams::new(near).ignore_query_point(false),
        );
        let body: Vec<[f32; 3]> = lattice
            .into_iter()
            .zip(crowded)
            .filter(|&(_, c)| c == 0)
            .map(|(p, _)| p)
            .collect();
        if body.is_empty() {
            return Err(SimError::Input(format!(
                "emit: no room for fluid at {centre:?} (the place is full or outside the box)"
            )));
        }
        let total = self.state.len() + body.len();
        if total > self.config.max_particles {
            return Err(SimError::Input(format!(
                "emit: {total} particles would exceed the limit of {} (--max-particles)",
                self.config.max_particles
            )));
        }
        Ok(body)
    }

    /// Moves the sphere toward the pointer by at most [`MAX_PUSH_STEP`].
    fn move_sphere(&mut self) {
        let (Some(o), Some(t)) = (&mut self.sphere, self.target) else {
            return;
        };
        let d: [f32; 3] = std::array::from_fn(|a| t[a] - o.centre[a]);
        let len = d.iter().map(|c| c * c).sum::<f32>().sqrt();
        if len == 0.0 {
            return;
        }
        let s = (MAX_PUSH_STEP / len).min(1.0);
        o.moved_to(std::array::from_fn(|a| o.centre[a] + s * d[a]));
        self.sim.set_obstacle(Some(o));
    }
}

/// The solver `kind` for `config`'s container, starting from `state`.
fn make(
    config: &LiveConfig,
    kind: SolverKind,
    state: &State,
) -> Result<Box<dyn Simulator>, SimError> {
    let learned = |model: &Option<Model>| {
        let model = model
            .clone()
            .ok_or_else(|| SimError::Input(format!("no {kind} model loaded")))?;
        Ok::<_, SimError>(SolverSpec::Learned {
            model: Box::new(model),
            options: config.options,
        })
    };
    let spec = match kind {
        SolverKind::Micelle => learned(&config.micelle)?,
        SolverKind::Cconv => learned(&config.cconv)?,
        SolverKind::Dpi => {
            return Err(SimError::Input(
                "dpi: the live view runs shipped models, and no DPI-Nets model ships".into(),
            ));
        }
        // PBF collides with the container's box, so a particle a network let
        // out is put back on the wall it crossed; frames of 1/50 s as the rest.
        SolverKind::Pbf => SolverSpec::Pbf(PbfRun {
            fps: micelle_core::FRAME_RATE,
            ..PbfRun::default()
        }),
        SolverKind::Dfsph => SolverSpec::Dfsph(DfsphRun {
            params: DfsphParams {
                remove_escaped: true,
                ..DfsphParams::default()
            },
            ..DfsphRun::default()
        }),
    };
    let start = Start {
        state: state.clone(),
        ..config.start.clone()
    };
    spec.build(&start, &Quiet)
}

#[cfg(test)]
mod tests {
    use super::*;
    use micelle_core::random_scene::RandomSceneParams;

    /// A small random 6K-box scene under DFSPH (no model needed).
    fn live() -> Live {
        let start = Start::random(
            3,
            &RandomSceneParams {
                particles: 600,
                ..RandomSceneParams::default()
            },
        )
        .unwrap();
        let config = LiveConfig {
            start,
            micelle: None,
            cconv: None,
            options: LearnedOptions::default(),
            max_particles: 2000,
        };
        Live::new(config, SolverKind::Dfsph).unwrap()
    }

    #[test]
    fn messages_parse_or_say_what_is_wrong() {
        assert_eq!(
            Command::parse(r#"{"type": "gravity", "value": [1, -9, 0]}"#).unwrap(),
            Command::Gravity {
                value: [1.0, -9.0, 0.0]
            }
        );
        assert_eq!(
            Command::parse(r#"{"type": "pause"}"#).unwrap(),
            Command::Pause {}
        );
        assert_eq!(
            Command::parse(r#"{"type": "solver", "value": "cconv"}"#).unwrap(),
            Command::Solver {
                value: SolverKind::Cconv
            }
        );
        for bad in [
            "",
            "[]",
            r#"{"value": [0, 0, 0]}"#,
            r#"{"type": "pause", "now": true}"#,
            r#"{"type": "push", "position": [0, 0]}"#,
            r#"{"type": "solver", "value": "sph"}"#,
        ] {
            let e = Command::parse(bad).unwrap_err().to_string();
            assert!(e.starts_with("bad message: "), "{bad}: {e}");
        }
    }

    #[test]
    fn commands_act_between_steps_and_refusals_change_nothing() {
        let mut l = live();
        assert!(l.advance().unwrap());
        assert_eq!(l.frame(), 1);
        // Refused: stepping while running, gravity too strong, a sphere too big.
        assert!(l.apply(Command::Step {}).is_err());
        assert!(
            l.apply(Command::Gravity {
                value: [0.0, -80.0, 0.0]
            })
            .is_err()
        );
        assert!(
            l.apply(Command::Gravity {
                value: [f32::NAN, 0.0, 0.0]
            })
            .is_err()
        );
        let p = [0.0, 0.5, 0.0];
        assert!(
            l.apply(Command::Push {
                position: p,
                radius: 3.0
            })
            .is_err()
        );
        let s = l.stats();
        assert_eq!((s.gravity, s.sphere, s.particles), (GRAVITY, None, 600));

        // Pause and step: one frame per step, none otherwise.
        l.apply(Command::Pause {}).unwrap();
        assert!(!l.advance().unwrap());
        l.apply(Command::Step {}).unwrap();
        assert!(l.advance().unwrap());
        assert!(!l.advance().unwrap());
        assert_eq!(l.frame(), 2);

        // A body of fluid on the 2r lattice, clear of the fluid there.
        let msg = l
            .apply(Command::Emit {
                position: None,
                size: Some(0.2),
                velocity: None,
            })
            .unwrap();
        assert_eq!(l.state().len(), 600 + 64, "{msg}");
        let body = &l.state().pos[600..];
        for p in body {
            let nearest = l.state().pos[..600]
                .iter()
                .map(|q| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f32>().sqrt())
                .fold(f32::INFINITY, f32::min);
            assert!(nearest > 1.8 * PARTICLE_RADIUS - 1e-6);
        }
        // Over the particle limit: refused, nothing added.
        let big = l.apply(Command::Emit {
            position: Some([0.0, 2.0, 0.0]),
            size: Some(1.2),
            velocity: None,
        });
        assert!(big.unwrap_err().to_string().contains("--max-particles"));
        assert_eq!(l.state().len(), 664);
        // Thrown too fast, or not finite: refused in one line, nothing added.
        for v in [[1e38, 0.0, 0.0], [0.0, -10.5, 0.0], [f32::NAN, 0.0, 0.0]] {
            let e = l
                .apply(Command::Emit {
                    position: Some([0.0, 0.6, 0.0]),
                    size: Some(0.1),
                    velocity: Some(v),
                })
                .unwrap_err()
                .to_string();
            assert!(e.contains("10 m/s") && !e.contains('\n'), "{e}");
        }
        assert_eq!(l.state().len(), 664);

        // The sphere follows the pointer at MAX_PUSH_STEP per frame.
        l.apply(Command::Push {
            position: [0.0, 1.0, 0.0],
            radius: 0.15,
        })
        .unwrap();
        l.apply(Command::Push {
            position: [0.5, 1.0, 0.0],
            radius: 0.15,
        })
        .unwrap();
        l.apply(Command::Step {}).unwrap();
        l.advance().unwrap();
        let (c, r) = l.stats().sphere.unwrap();
        assert_eq!(r, 0.15);
        assert!((c[0] - MAX_PUSH_STEP).abs() < 1e-6, "{c:?}");
        l.apply(Command::Release {}).unwrap();
        assert_eq!(l.stats().sphere, None);

        // Reset: frame 0, the scene's particles and gravity.
        l.apply(Command::Gravity {
            value: [3.0, -9.0, 0.0],
        })
        .unwrap();
        l.apply(Command::Reset {}).unwrap();
        let s = l.stats();
        assert_eq!(
            (s.frame, s.particles, s.gravity, s.paused),
            (0, 600, GRAVITY, true)
        );
        assert_eq!(l.state(), &l.config.start.state);
        // A solver without a model is refused and the running one stays.
        assert!(
            l.apply(Command::Solver {
                value: SolverKind::Cconv
            })
            .is_err()
        );
        assert_eq!(l.stats().solver, "dfsph");
    }
}
