//! The solver's parameters under NVIDIA FleX's names (`NvFlexParams`), with the
//! values PyFleX's `yz_DamBreak` scene sets or leaves at PyFleX's defaults
//! (docs/pbf.md, "Parameters"). Lengths are FleX units (the scene's metres; the
//! DeepLagrangianFluids records are these scaled by 1/1.1).

use serde::{Deserialize, Serialize};

/// PBF settings, FleX's names in snake case. `Default` is the DamBreak scene.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "camelCase")]
pub struct PbfParams {
    /// `radius`: the interaction radius, which is the SPH kernel support h (m).
    /// DamBreak 0.1.
    pub radius: f32,
    /// `fluidRestDistance`: the particle spacing at rest (m); sets the rest
    /// density and the cohesion's zero crossing. DamBreak 0.055.
    pub fluid_rest_distance: f32,
    /// `numSubsteps`: substeps per frame. DamBreak 2.
    pub num_substeps: usize,
    /// `numIterations`: Jacobi density iterations per substep. DamBreak 4.
    pub num_iterations: usize,
    /// `gravity` (m/s²). PyFleX (0, -9.8, 0).
    pub gravity: [f32; 3],
    /// `viscosity`: the XSPH rate (1/s): each substep moves a particle's
    /// velocity towards its neighbours' kernel average by `dt · viscosity`.
    /// DamBreak 2.
    pub viscosity: f32,
    /// `vorticityConfinement`: strength of the confinement force, `ε h (N ×
    /// ω)` with `ε = vorticityConfinement / 40` (dimensionless;
    /// [`crate::velocity::VORTICITY_SCALE`]). DamBreak 40.
    pub vorticity_confinement: f32,
    /// `cohesion`: strength of the pair cohesion (dimensionless). DamBreak 0.02.
    pub cohesion: f32,
    /// `solidPressure`: how much of a rest-density fluid the planes stand for
    /// in a particle's density: `ρ_i += solidPressure · ρ0 Φ(d)` per plane at
    /// distance d (docs/pbf.md, "Solid pressure"). PyFleX's DamBreak sets 0;
    /// default 1, without which the fluid packs against the planes.
    pub solid_pressure: f32,
    /// `relaxationFactor`: over-relaxation of each iteration's position
    /// correction, which is scaled by `1 + relaxationFactor`. DamBreak 0.
    pub relaxation_factor: f32,
    /// `collisionDistance`: the distance particles keep from the planes (m).
    /// DamBreak 0.01.
    pub collision_distance: f32,
    /// `dynamicFriction`: Coulomb friction against the planes. DamBreak 0.01.
    pub dynamic_friction: f32,
    /// `maxAcceleration`: bound on a substep's velocity change per second
    /// (m/s²). PyFleX 100.
    pub max_acceleration: f32,
    /// `maxSpeed`: bound on a particle's speed (m/s). PyFleX unbounded.
    pub max_speed: f32,
    /// How the particles pack at the rest density (FleX: "the distance fluid
    /// particles are spaced at the rest density"). Default
    /// [`RestPacking::Cubic`].
    pub rest_packing: RestPacking,
    /// Constraint-force mixing of the density constraint's λ, as a fraction of
    /// the denominator of a particle at rest density (FleX does not expose it;
    /// SPlisHSPlasH uses an absolute 1e-6). Default 1e-4.
    pub constraint_mixing: f32,
}

impl Default for PbfParams {
    fn default() -> Self {
        PbfParams {
            radius: 0.1,
            fluid_rest_distance: 0.055,
            num_substeps: 2,
            num_iterations: 4,
            gravity: [0.0, -9.8, 0.0],
            viscosity: 2.0,
            vorticity_confinement: 40.0,
            cohesion: 0.02,
            relaxation_factor: 0.0,
            solid_pressure: 1.0,
            collision_distance: 0.01,
            dynamic_friction: 0.01,
            max_acceleration: 100.0,
            max_speed: f32::MAX,
            rest_packing: RestPacking::Cubic,
            constraint_mixing: 1e-4,
        }
    }
}

/// The lattice whose kernel sum at spacing `fluidRestDistance` is the rest
/// density ρ0 (docs/pbf.md, "Rest density").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "camelCase")]
pub enum RestPacking {
    /// The cubic lattice FleX seeds fluid blocks on: a block as seeded is at
    /// rest density, as DFSPH's and DeepLagrangianFluids' fluids are.
    Cubic,
    /// A close packing of nearest distance `fluidRestDistance` (the SPNets
    /// PBF's recipe): √2 times as dense, so a seeded block contracts.
    ClosePacked,
}

/// What went wrong. Every variant names the parameter, or the substep and the
/// particle.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum PbfError {
    /// A parameter outside the range the solver can run.
    #[error("PBF parameter {name} = {value}: {why}")]
    BadParam {
        /// FleX's name of the parameter.
        name: &'static str,
        /// The value given.
        value: f64,
        /// What it must be.
        why: &'static str,
    },
    /// Positions and velocities of different lengths, or a non-finite input.
    #[error("PBF input: {0}")]
    Input(String),
    /// A position or velocity became NaN or infinite.
    #[error("PBF substep {substep}: particle {particle} has a non-finite position or velocity")]
    NonFinite {
        /// Substep index (0-based).
        substep: u64,
        /// Particle index.
        particle: usize,
    },
}

impl PbfParams {
    /// Refuses values the solver cannot run, naming the first (FleX's name).
    pub fn check(&self) -> Result<(), PbfError> {
        let bad = |name, value: f32, why| {
            Err(PbfError::BadParam {
                name,
                value: value as f64,
                why,
            })
        };
        let positive = "must be positive and finite";
        let non_negative = "must be zero or positive, and finite";
        if !(self.radius > 0.0 && self.radius.is_finite()) {
            return bad("radius", self.radius, positive);
        }
        if !(self.fluid_rest_distance > 0.0 && self.fluid_rest_distance < self.radius) {
            return bad(
                "fluidRestDistance",
                self.fluid_rest_distance,
                "must be positive and below radius (the kernel support)",
            );
        }
        if self.num_substeps == 0 || self.num_substeps > 64 {
            return bad("numSubsteps", self.num_substeps as f32, "must be 1 to 64");
        }
        if self.num_iterations == 0 || self.num_iterations > 1000 {
            return bad(
                "numIterations",
                self.num_iterations as f32,
                "must be 1 to 1000",
            );
        }
        if let Some(g) = self.gravity.iter().find(|g| !g.is_finite()) {
            return bad("gravity", *g, "must be finite");
        }
        for (name, v) in [
            ("viscosity", self.viscosity),
            ("vorticityConfinement", self.vorticity_confinement),
            ("cohesion", self.cohesion),
            ("relaxationFactor", self.relaxation_factor),
            ("solidPressure", self.solid_pressure),
            ("collisionDistance", self.collision_distance),
            ("dynamicFriction", self.dynamic_friction),
            ("constraintMixing", self.constraint_mixing),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(name, v, non_negative);
            }
        }
        if self.relaxation_factor >= 1.0 {
            return bad(
                "relaxationFactor",
                self.relaxation_factor,
                "must be below 1 (a Jacobi correction over-relaxed 2x or more diverges)",
            );
        }
        if self.collision_distance >= self.radius {
            return bad(
                "collisionDistance",
                self.collision_distance,
                "must be below radius",
            );
        }
        for (name, v) in [
            ("maxAcceleration", self.max_acceleration),
            ("maxSpeed", self.max_speed),
        ] {
            if v.is_nan() || v <= 0.0 {
                return bad(name, v, "must be positive");
            }
        }
        Ok(())
    }

    /// The substep (s) of a frame of `frame_dt` seconds.
    pub fn substep(&self, frame_dt: f32) -> f32 {
        frame_dt / self.num_substeps as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dambreak_defaults_pass_and_bad_values_are_named() {
        PbfParams::default().check().unwrap();
        let cases: [(PbfParams, &str); 6] = [
            (
                PbfParams {
                    radius: 0.0,
                    ..Default::default()
                },
                "radius = 0",
            ),
            (
                PbfParams {
                    fluid_rest_distance: 0.2,
                    ..Default::default()
                },
                "fluidRestDistance = 0.2",
            ),
            (
                PbfParams {
                    num_iterations: 0,
                    ..Default::default()
                },
                "numIterations = 0",
            ),
            (
                PbfParams {
                    viscosity: -1.0,
                    ..Default::default()
                },
                "viscosity = -1",
            ),
            (
                PbfParams {
                    cohesion: f32::NAN,
                    ..Default::default()
                },
                "cohesion = NaN",
            ),
            (
                PbfParams {
                    relaxation_factor: 1.5,
                    ..Default::default()
                },
                "relaxationFactor = 1.5",
            ),
        ];
        for (p, want) in cases {
            let e = p.check().unwrap_err().to_string();
            assert!(e.starts_with("PBF parameter ") && e.contains(want), "{e}");
            assert!(!e.contains('\n'), "{e}");
        }
    }

    #[test]
    fn a_config_with_an_unknown_name_is_refused() {
        let e = serde_json::from_str::<PbfParams>(r#"{"viscosty": 1.0}"#).unwrap_err();
        assert!(e.to_string().contains("viscosty"), "{e}");
        let p: PbfParams = serde_json::from_str(r#"{"viscosity": 1.0}"#).unwrap();
        assert_eq!(p.viscosity, 1.0);
        assert_eq!(p.cohesion, 0.02);
    }
}
