//! The learned solvers as [`Simulator`]s: the CConv network (one step per
//! frame) and the Micelle net (with NN-RK2 two frames per network call), each
//! holding its container's wall particles and their search grid; and DPI-Nets
//! (a Table 1 baseline), which sees the walls as their planes.

use crate::nn_rk2::NnRk2;
use crate::obstacle::Obstacle;
use crate::relax::Relaxation;
use crate::simulator::{SolverReport, State};
use crate::{SimError, Simulator};
use micelle_core::gridding::Micelles;
use micelle_core::stages::Stages;
use micelle_core::{PointGrid, Walls};
use micelle_learn::CConvNet;
use micelle_learn::dpi_net::{DpiNet, WallPlanes};
use micelle_learn::micelle_net::MicelleStats;
use serde::Serialize;
use std::fmt;

/// What a learned rollout reports besides its timings.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct LearnedReport {
    /// Particles were projected back into the container after every frame.
    pub project: bool,
    /// Particle-frames that the projection moved.
    pub projected_particle_frames: usize,
    /// The Micelle net's micelles over its network calls.
    pub micelle_stats: Option<MicelleStats>,
}

impl fmt::Display for LearnedReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.project {
            writeln!(
                f,
                "  projection: {} particle-frames moved back into the box",
                self.projected_particle_frames
            )?;
        }
        if let Some(m) = self.micelle_stats.as_ref().filter(|m| m.calls > 0) {
            writeln!(
                f,
                "  micelles: {:.0} per network call, {:.1} particles each ({} calls)",
                m.micelles as f64 / m.calls as f64,
                m.particles as f64 / m.micelles.max(1) as f64,
                m.calls
            )?;
        }
        Ok(())
    }
}

/// The CConv network stepping a scene.
pub struct CConvSim {
    net: CConvNet,
    walls: ObstacleWalls,
    /// Stage times of every step so far, summed.
    stages: Stages,
}

impl CConvSim {
    /// `net` in the container of `walls`.
    pub fn new(net: CConvNet, walls: &Walls) -> CConvSim {
        CConvSim {
            walls: ObstacleWalls::new(walls, net.radius()),
            net,
            stages: Stages::default(),
        }
    }

    /// Stage times of every step so far, summed.
    pub fn stages(&self) -> &Stages {
        &self.stages
    }
}

/// The walls a network sees: the container's, with a moving obstacle's
/// particles after them, and their search grid (rebuilt when the obstacle moves).
struct ObstacleWalls {
    walls: Walls,
    /// Wall particles of the container (the first ones).
    container: usize,
    grid: PointGrid,
    radius: f32,
}

impl ObstacleWalls {
    fn new(container: &Walls, radius: f32) -> ObstacleWalls {
        ObstacleWalls {
            walls: container.clone(),
            container: container.len(),
            grid: container.grid(radius),
            radius,
        }
    }

    fn set_obstacle(&mut self, obstacle: Option<&Obstacle>) {
        let w = &mut self.walls;
        w.pos.truncate(self.container);
        w.normals.truncate(self.container);
        if let Some(o) = obstacle {
            w.pos.extend_from_slice(&o.walls.pos);
            w.normals.extend_from_slice(&o.walls.normals);
        }
        self.grid.build(&w.pos, self.radius);
    }
}

impl Simulator for CConvSim {
    fn label(&self) -> String {
        // CConv's network, in its own convolutions or a baseline's.
        self.net.basis.name().into()
    }

    fn step(&mut self, state: &mut State) -> Result<(), SimError> {
        let w = &self.walls;
        let o = self.net.step(
            &state.pos,
            &state.vel,
            &w.walls.pos,
            &w.walls.normals,
            &w.grid,
        );
        self.stages += &o.trace.seconds;
        state.pos = o.pos;
        state.vel = o.vel;
        Ok(())
    }

    fn set_gravity(&mut self, gravity: [f32; 3]) {
        self.net.gravity = gravity;
    }

    fn set_obstacle(&mut self, obstacle: Option<&Obstacle>) {
        self.walls.set_obstacle(obstacle);
    }

    fn report(&self) -> Box<dyn SolverReport> {
        Box::new(LearnedReport::default())
    }
}

/// DPI-Nets stepping a scene (docs/baselines.md): one step per frame, the
/// container's walls as their planes. Gravity is what it learned from its data
/// and a moving obstacle is not one of its wall nodes: `set_gravity` and
/// `set_obstacle` leave it as it is.
pub struct DpiSim {
    net: DpiNet,
    planes: WallPlanes,
}

impl DpiSim {
    /// `net` in the container of `walls`.
    pub fn new(net: DpiNet, walls: &Walls) -> DpiSim {
        DpiSim {
            planes: WallPlanes::of(walls),
            net,
        }
    }
}

impl Simulator for DpiSim {
    fn label(&self) -> String {
        "dpi".into()
    }

    fn step(&mut self, state: &mut State) -> Result<(), SimError> {
        let o = self.net.step(&state.pos, &state.vel, &self.planes);
        state.pos = o.pos;
        state.vel = o.vel;
        Ok(())
    }

    fn set_gravity(&mut self, _: [f32; 3]) {}

    fn set_obstacle(&mut self, _: Option<&Obstacle>) {}

    fn report(&self) -> Box<dyn SolverReport> {
        Box::new(LearnedReport::default())
    }
}

/// The Micelle net stepping a scene through its rollout driver ([`NnRk2`]),
/// the frames made without a network call relaxed when asked.
pub struct MicelleSim {
    driver: NnRk2,
    walls: ObstacleWalls,
    /// Relaxes the frames made without a network call (`None`: as NN-RK2 made them).
    relax: Option<Relaxation>,
    /// Stage times of every frame so far, summed: the network calls' and the
    /// relaxation's.
    stages: Stages,
    /// The micelles of the last network call.
    last_micelles: Micelles,
}

impl MicelleSim {
    /// `driver` in the container of `walls`.
    pub fn new(driver: NnRk2, walls: &Walls) -> MicelleSim {
        MicelleSim {
            walls: ObstacleWalls::new(walls, driver.net.radius()),
            driver,
            relax: None,
            stages: Stages::default(),
            last_micelles: Micelles::default(),
        }
    }

    /// With `passes` passes of pressure relaxation ([`Relaxation`]) on every frame
    /// made without a network call, against the walls of `walls` (0: none).
    pub fn relaxed(mut self, passes: usize, walls: &Walls) -> MicelleSim {
        self.relax = (passes > 0).then(|| Relaxation::new(walls, passes));
        self
    }

    /// Stage times of every frame so far, summed: the network calls' stages,
    /// and `relax` where frames are relaxed.
    pub fn stages(&self) -> &Stages {
        &self.stages
    }

    /// The micelles of the last network call (none before the first).
    pub fn last_micelles(&self) -> &Micelles {
        &self.last_micelles
    }
}

impl Simulator for MicelleSim {
    fn label(&self) -> String {
        if self.driver.options.rk2 {
            "micelle+rk2".into()
        } else {
            "micelle".into()
        }
    }

    fn step(&mut self, state: &mut State) -> Result<(), SimError> {
        let w = &self.walls;
        let (mut x, mut v, call) = self.driver.advance(
            &w.grid,
            &state.pos,
            &state.vel,
            &w.walls.pos,
            &w.walls.normals,
        );
        match call {
            Some(step) => {
                self.stages += &step.seconds;
                self.last_micelles = step.micelles;
            }
            None => {
                if let Some(r) = &mut self.relax {
                    let dt = self.driver.net.frame_dt;
                    self.stages.time("relax", || r.apply(&mut x, &mut v, dt));
                }
            }
        }
        state.pos = x;
        state.vel = v;
        Ok(())
    }

    fn set_gravity(&mut self, gravity: [f32; 3]) {
        self.driver.net.gravity = gravity;
    }

    fn set_obstacle(&mut self, obstacle: Option<&Obstacle>) {
        self.walls.set_obstacle(obstacle);
    }

    fn restart(&mut self) {
        self.driver.restart();
    }

    fn report(&self) -> Box<dyn SolverReport> {
        Box::new(LearnedReport {
            micelle_stats: Some(self.driver.stats.clone()),
            ..LearnedReport::default()
        })
    }
}
