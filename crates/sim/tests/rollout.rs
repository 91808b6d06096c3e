//! The rollout loop and model loading, through the library (no binary).

use micelle_learn::{CConvNet, MicelleNet};
use micelle_sim::learned::LearnedReport;
use micelle_sim::rollout::{Discard, FileSink, Quiet};
use micelle_sim::simulator::State;
use micelle_sim::{LearnedOptions, Model, SimError, Simulator, SolverReport, Start, rollout};

/// The default box scene with 300 of its fluid particles.
fn start() -> Start {
    let mut s = Start::default_box().unwrap();
    s.state.pos.truncate(300);
    s.state.vel.truncate(300);
    s.scene = None;
    s
}

#[test]
fn a_learned_rollout_writes_every_frame_and_reports_them() {
    let s = start();
    let dir = tempfile::tempdir().unwrap();
    let model = Model::Cconv(CConvNet::init(1));
    let mut sim = LearnedOptions::default().simulator(&model, &s.walls);
    let mut sink = FileSink::new(
        dir.path(),
        &s.scene_id,
        &s.walls,
        true,
        &[],
        micelle_core::FRAME_RATE,
    );
    let summary = rollout(&mut sim, &s, 3, &mut sink, &Quiet).unwrap();
    assert_eq!((summary.solver.as_str(), summary.frames), ("cconv", 3));
    assert_eq!(summary.error, None);
    let r = micelle_io::Rollout::load(&dir.path().join(&s.scene_id)).unwrap();
    assert_eq!(r.frame_ids, vec![0, 1, 2, 3]);
    assert_eq!(r.pos[0], s.state.pos);
    // The rollout is the simulator stepped by hand, frame for frame.
    let mut by_hand = LearnedOptions::default().simulator(&model, &s.walls);
    let mut st = s.state.clone();
    for k in 1..=3 {
        by_hand.step(&mut st).unwrap();
        assert_eq!(r.pos[k], st.pos, "frame {k}");
    }
}

/// A simulator that breaks at its second frame.
struct Breaks(usize);

impl Simulator for Breaks {
    fn label(&self) -> String {
        "breaks".into()
    }
    fn step(&mut self, state: &mut State) -> Result<(), SimError> {
        self.0 += 1;
        if self.0 == 2 {
            state.pos[7][1] = f32::NAN;
        }
        Ok(())
    }
    // It only breaks: no gravity, no obstacle.
    fn set_gravity(&mut self, _: [f32; 3]) {}
    fn set_obstacle(&mut self, _: Option<&micelle_sim::obstacle::Obstacle>) {}
    fn report(&self) -> Box<dyn SolverReport> {
        Box::new(LearnedReport::default())
    }
}

#[test]
fn a_broken_state_ends_the_rollout_naming_frame_and_particle() {
    let s = start();
    let summary = rollout(&mut Breaks(0), &s, 5, &mut Discard, &Quiet).unwrap();
    assert_eq!(summary.frames, 1);
    let e = summary.error.unwrap();
    assert!(e.starts_with("frame 2:") && e.contains("particle 7"), "{e}");
}

#[test]
fn projection_keeps_the_fluid_in_the_box_and_counts_what_it_moved() {
    let s = start();
    let model = Model::Micelle(MicelleNet::init(2));
    let opts = LearnedOptions {
        project: true,
        rk2: true,
        ..LearnedOptions::default()
    };
    let mut sim = opts.simulator(&model, &s.walls);
    assert_eq!(sim.label(), "micelle+rk2");
    let mut st = s.state.clone();
    for _ in 0..4 {
        sim.step(&mut st).unwrap();
    }
    let (lo, hi) = s.walls.inner_bounds(micelle_core::PARTICLE_RADIUS);
    assert!(
        st.pos
            .iter()
            .all(|p| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]))
    );
    let report = sim.report();
    let r = report
        .downcast_ref::<LearnedReport>()
        .expect("a learned report");
    assert!(r.project);
    // NN-RK2: two network calls for four frames.
    assert_eq!(r.micelle_stats.as_ref().unwrap().calls, 2);
}

#[test]
fn models_load_by_their_architecture_and_refuse_the_other() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let net = MicelleNet::init(4);
    use micelle_learn::Trainable;
    let mut meta = net.metadata();
    meta.insert("arch".into(), "micelle".into());
    micelle_learn::tensors::write_f32(&path, &net.named_params(), meta).unwrap();
    let m = Model::load(&path).unwrap();
    assert_eq!(m.arch(), "micelle");
    let Model::Micelle(back) = m else {
        panic!("a Micelle model")
    };
    assert_eq!(back, net);
    let e = Model::load_cconv(&path).unwrap_err().to_string();
    assert!(e.contains("m.safetensors") && e.contains("Micelle"), "{e}");
    // The published weights carry no arch: CConv.
    let published = Model::load(std::path::Path::new("models/cconv-dlf.safetensors")).unwrap();
    assert_eq!(published.arch(), "cconv");
    // A file from a newer micelle is refused, not misread.
    let mut meta = net.metadata();
    meta.insert("arch".into(), "micelle".into());
    meta.insert("format".into(), "2".into());
    micelle_learn::tensors::write_f32(&path, &net.named_params(), meta).unwrap();
    let e = Model::load(&path).unwrap_err().to_string();
    assert!(
        e.contains("m.safetensors") && e.contains("model format 2, newer"),
        "{e}"
    );
    // A file that is not a model names itself.
    std::fs::write(&path, b"not a model").unwrap();
    let e = Model::load(&path).unwrap_err().to_string();
    assert!(
        e.contains("m.safetensors") && e.contains("safetensors"),
        "{e}"
    );
}
