//! The learned solvers as [`Simulator`]s: the CConv network (one step per
//! frame) and the Micelle net (with NN-RK2 two frames per network call), each
//! holding its container's wall particles and their search grid.

use crate::simulator::{LearnedReport, SolverReport, State};
use crate::{SimError, Simulator};
use micelle_core::{PointGrid, Walls};
use micelle_learn::CConvNet;
use micelle_learn::micelle_net::{MicelleRollout, MicelleSolver};

/// The CConv network stepping a scene.
pub struct CConvSim {
    net: CConvNet,
    walls: Walls,
    grid: PointGrid,
}

impl CConvSim {
    /// `net` in the container of `walls`.
    pub fn new(net: CConvNet, walls: &Walls) -> CConvSim {
        CConvSim {
            grid: net.wall_grid(&walls.pos),
            net,
            walls: walls.clone(),
        }
    }
}

impl Simulator for CConvSim {
    fn label(&self) -> String {
        "cconv".into()
    }

    fn step(&mut self, state: &mut State) -> Result<(), SimError> {
        let o = self.net.step(
            &state.pos,
            &state.vel,
            &self.walls.pos,
            &self.walls.normals,
            &self.grid,
        );
        state.pos = o.pos;
        state.vel = o.vel;
        Ok(())
    }

    fn report(&self) -> SolverReport {
        SolverReport::Learned(LearnedReport::default())
    }
}

/// The Micelle net stepping a scene, carrying its predicted scales (and a due
/// NN-RK2 frame) from frame to frame.
pub struct MicelleSim {
    solver: MicelleSolver,
    walls: Walls,
    grid: PointGrid,
    rollout: MicelleRollout,
}

impl MicelleSim {
    /// `solver` in the container of `walls`.
    pub fn new(solver: MicelleSolver, walls: &Walls) -> MicelleSim {
        MicelleSim {
            grid: walls.grid(solver.net.radius()),
            solver,
            walls: walls.clone(),
            rollout: MicelleRollout::default(),
        }
    }
}

impl Simulator for MicelleSim {
    fn label(&self) -> String {
        if self.solver.rk2 {
            "micelle+rk2".into()
        } else {
            "micelle".into()
        }
    }

    fn step(&mut self, state: &mut State) -> Result<(), SimError> {
        let (x, v, _) = self.solver.advance(
            &self.grid,
            &mut self.rollout,
            &state.pos,
            &state.vel,
            &self.walls.pos,
            &self.walls.normals,
        );
        state.pos = x;
        state.vel = v;
        Ok(())
    }

    fn restart(&mut self) {
        self.rollout = MicelleRollout::default();
    }

    fn report(&self) -> SolverReport {
        SolverReport::Learned(LearnedReport {
            micelle_stats: self.solver.stats.lock().ok().map(|s| s.clone()),
            ..LearnedReport::default()
        })
    }
}
