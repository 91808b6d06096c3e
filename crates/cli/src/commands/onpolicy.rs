//! `micelle onpolicy --student M --data GT --out DIR`: a student model's own
//! states on the training scenes, each continued by a teacher
//! (`micelle_sim::onpolicy`), as records that `micelle train --extra-data DIR`
//! trains on beside the ground truth; resumable.

use super::print_json;
use crate::progress::{self, Bar};
use anyhow::Result;
use micelle_sim::Model;
use micelle_sim::onpolicy::{OnPolicySpec, Teacher, generate_onpolicy};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The model whose rollouts give the states (.safetensors)
    #[arg(long)]
    student: PathBuf,
    /// The model that labels them (default: the published CConv), or `pbf`:
    /// the DamBreak data's solver continues each state (for a student of the
    /// DamBreak)
    #[arg(long, default_value = "models/cconv-dlf.safetensors")]
    teacher: PathBuf,
    /// Ground-truth data whose training scenes the student rolls out (its train/ if it has one)
    #[arg(long)]
    data: PathBuf,
    /// Output folder (train/ is made inside)
    #[arg(long)]
    out: PathBuf,
    /// Frames the student rolls out from each scene's frame 0
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// Frames between two start states
    #[arg(long, default_value_t = 4)]
    every: usize,
    /// Teacher frames after each start (windows per start: this minus 1)
    #[arg(long, default_value_t = 4)]
    label_frames: usize,
    /// How the student rolls out (e.g. --rk2 for a Micelle net, as it is used)
    #[command(flatten)]
    student_flags: super::RolloutFlags,
    /// Stop a scene's rollout once more than this fraction of its particles is outside the box
    #[arg(long, default_value_t = 0.05)]
    max_outside: f64,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let student = a.student_flags.load_model(&a.student)?;
    let teacher = if a.teacher == std::path::Path::new("pbf") && !a.teacher.exists() {
        Teacher::Pbf(micelle_sim::pbf::PbfRun::default())
    } else {
        Teacher::Model(Box::new(Model::load(&a.teacher)?))
    };
    let spec = OnPolicySpec {
        data: a.data,
        student_options: a.student_flags.options(),
        student: a.student,
        teacher: a.teacher,
        frames: a.frames,
        every: a.every,
        label_frames: a.label_frames,
        max_outside: a.max_outside,
    };
    let bar = Bar(progress::bar(0, "onpolicy", a.json));
    let summary = generate_onpolicy(&spec, &student, &teacher, &a.out, &bar)?;
    bar.0.finish_and_clear();
    if a.json {
        print_json(&summary);
    } else {
        println!(
            "onpolicy: {} scenes in {} ({} made, {} already finished): {} starts, {} training windows in {:.1} s",
            summary.scenes,
            a.out.display(),
            summary.made,
            summary.skipped,
            summary.starts,
            summary.windows,
            summary.seconds
        );
        if summary.teacher_failed > 0 {
            println!(
                "  the teacher blew up from {} start states (skipped)",
                summary.teacher_failed
            );
        }
        println!("  start frame   median p99 compression %   scenes");
        for c in &summary.compression_by_frame {
            println!(
                "  {:>11}   {:>24.1}   {:>6}",
                c.frame, c.median_p99_pct, c.scenes
            );
        }
    }
    Ok(())
}
