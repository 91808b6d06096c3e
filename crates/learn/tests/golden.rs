//! Golden vectors from Open3D's ContinuousConv and the published network
//! (`tests/fixtures/`, copied from shared/reference/cconv and cconv_golden).

mod common;

use common::{fixture, model, read_npz};
use micelle_learn::CConvNet;
use micelle_learn::Trainable;
use micelle_learn::bf16::Precision;
use micelle_learn::cconv::geometry::{
    ConvConfig, ConvGeometry, CoordinateMapping, Radius, radius_of_extent,
};
use micelle_learn::cconv::op::{ConvWeights, conv_backward, conv_forward};
use micelle_learn::reference::check_file;
use micelle_learn::tensors::TensorFile;

fn max_rel(got: &[f32], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-30);
    got.iter()
        .zip(want)
        .fold(0f64, |m, (a, b)| m.max((*a as f64 - b).abs()))
        / scale
}

fn max_abs(got: &[f32], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .fold(0f64, |m, (a, b)| m.max((*a as f64 - b).abs()))
}

#[test]
fn public_reference_files_pass() {
    for f in ["cconv_layer.safetensors", "network_step.safetensors"] {
        let cases = check_file(&fixture(f)).unwrap();
        assert!(cases.len() >= 6, "{f}");
        for c in &cases {
            assert!(
                c.pass,
                "{f} {}: max abs {:e} max rel {:e} (tolerance {:e} {})",
                c.tensor, c.max_abs, c.max_rel, c.tolerance, c.kind
            );
        }
    }
}

#[test]
fn unit_cases_a_b_c() {
    let z = read_npz(&fixture("cconv_unit_cases.npz"));
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("golden_meta.json")).unwrap())
            .unwrap();
    let inp = z["inp_pos"].vec3();
    let out = z["out_pos"].vec3();
    let feats = z["inp_feat"].f32();
    let extent = z["extent"].data[0] as f32;
    for (case, m) in meta["cconv_cases"].as_object().unwrap() {
        let ks: Vec<usize> = m["kernel_size"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let cfg = ConvConfig {
            kernel_size: [ks[0], ks[1], ks[2]],
            mapping: CoordinateMapping::parse(m["coordinate_mapping"].as_str().unwrap()).unwrap(),
            align_corners: m["align_corners"].as_bool().unwrap(),
            normalize: m["normalize"].as_bool().unwrap(),
            window: m["window"].as_bool().unwrap(),
            ignore_query_point: m["ignore"].as_bool().unwrap(),
            offset: [0.0; 3],
        };
        let key = |k: &str| format!("{case}/{k}");
        let kernel = &z[&key("kernel")];
        let (cin, cout) = (5, 3);
        assert_eq!(kernel.shape, vec![ks[0], ks[1], ks[2], cin, cout]);
        let geom = ConvGeometry::build(&inp, &out, Radius::Fixed(radius_of_extent(extent)), &cfg);
        let counts: Vec<f64> = geom.counts().iter().map(|&c| c as f64).collect();
        assert_eq!(
            counts,
            z[&key("neighbor_count")].data,
            "{case}: neighbour counts"
        );
        let mut y = vec![0f32; out.len() * cout];
        conv_forward(
            &geom,
            &feats,
            ConvWeights::new(&kernel.f32(), &z[&key("bias")].f32(), cin, cout),
            &mut y,
            Precision::F32,
        );
        assert!(
            max_rel(&y, &z[&key("out")].data) < 1e-5,
            "{case}: out {:e}",
            max_rel(&y, &z[&key("out")].data)
        );
        let g = conv_backward(
            &geom,
            &feats,
            ConvWeights::new(&kernel.f32(), &[], cin, cout),
            &z[&key("upstream_grad")].f32(),
            true,
            Precision::F32,
        );
        for (name, got) in [
            ("grad_inp_feat", &g.feats),
            ("grad_kernel", &g.kernel),
            ("grad_bias", &g.bias),
        ] {
            let e = max_rel(got, &z[&key(name)].data);
            assert!(e < 2e-5, "{case}: {name} {e:e}");
        }
    }
}

#[test]
fn published_weights_load_with_the_right_shapes() {
    let w = TensorFile::read(&model("cconv-dlf.safetensors")).unwrap();
    let net = CConvNet::from_tensors(&w, "").unwrap();
    assert_eq!(net.num_parameters(), 692_902);
    // Sanity values of docs/cconv_spec.md §6.
    approx::assert_abs_diff_eq!(net.conv0_fluid.bias[0], 0.038642, epsilon = 1e-6);
    approx::assert_abs_diff_eq!(net.denses[2].bias[1], 0.084319, epsilon = 1e-6);
    assert_eq!(net.gravity, [0.0, -9.81, 0.0]);
    // A file of the wrong shape is a one-line error naming the tensor.
    let mut bad = w.clone();
    bad.tensors.get_mut("conv1.kernel").unwrap().shape = vec![4, 4, 4, 95, 64];
    let e = CConvNet::from_tensors(&bad, "").unwrap_err().to_string();
    assert!(
        e.contains("conv1.kernel") && e.contains("[4, 4, 4, 95, 64]"),
        "{e}"
    );
}

#[test]
fn model_step_and_rollout_of_the_700_particle_box_scene() {
    let z = read_npz(&fixture("model_step_box_scene.npz"));
    let net = CConvNet::from_tensors(
        &TensorFile::read(&model("cconv-dlf.safetensors")).unwrap(),
        "",
    )
    .unwrap();
    let (bx, bn) = (z["box"].vec3(), z["box_normals"].vec3());
    let walls = net.wall_grid(&bx);
    let (pos0, vel0) = (z["pos0"].vec3(), z["vel0"].vec3());
    let out = net.step(&pos0, &vel0, &bx, &bn, &walls);
    let t = &out.trace;
    let flat = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    assert!(max_abs(&flat(&t.pos_pred), &z["pos_after_gravity"].data) < 1e-6);
    assert!(max_abs(&flat(&t.vel_pred), &z["vel_after_gravity"].data) < 1e-6);
    for (name, got) in [
        ("conv0_fluid_out", &t.conv0_fluid),
        ("conv0_obstacle_out", &t.conv0_obstacle),
        ("dense0_fluid_out", &t.dense0_fluid),
        ("layer0_concat", &t.h[0]),
        ("layer1_out", &t.h[1]),
        ("layer2_out", &t.h[2]),
        ("layer3_out", &t.h[3]),
    ] {
        let e = max_rel(got, &z[name].data);
        assert!(e < 1e-4, "{name}: {e:e}");
    }
    let counts: Vec<f64> = t.fluid_counts.iter().map(|&c| c as f64).collect();
    assert_eq!(counts, z["num_fluid_neighbors"].data);
    let wall_counts: Vec<f64> = t.wall_counts.iter().map(|&c| c as f64).collect();
    assert_eq!(wall_counts, z["obstacle_neighbor_count"].data);
    assert!(max_abs(&flat(&out.pos), &z["pos1"].data) < 1e-5);
    assert!(max_abs(&flat(&out.vel), &z["vel1"].data) < 5e-4);
    // 50-step rollout: tight at first, looser as float noise grows chaotically
    // (two Open3D builds differ by 2.9e-5 m at step 25 and 3.3e-4 m at step 50 on
    // another box scene, shared/reference/cconv/README.md).
    let (rp, n) = (&z["rollout_pos"], pos0.len());
    let (mut x, mut v) = (pos0, vel0);
    for k in 1..=50 {
        let o = net.step(&x, &v, &bx, &bn, &walls);
        x = o.pos;
        v = o.vel;
        let want = &rp.data[k * n * 3..(k + 1) * n * 3];
        let e = max_abs(&flat(&x), want);
        let tol = match k {
            0..=5 => 1e-5,
            6..=25 => 1e-4,
            _ => 2e-3,
        };
        let mean = flat(&x)
            .iter()
            .zip(want)
            .map(|(a, b)| (*a as f64 - b).abs())
            .sum::<f64>()
            / want.len() as f64;
        assert!(mean < tol / 10.0, "rollout step {k}: mean error {mean:e}");
        if k % 10 == 0 {
            eprintln!("rollout step {k}: max |x - x_open3d| = {e:.2e} m");
        }
        assert!(e < tol, "rollout step {k}: {e:e}");
    }
}

#[test]
fn two_step_loss_and_every_parameter_gradient() {
    use micelle_learn::train::{Sample, two_step_loss};
    let z = read_npz(&fixture("loss_grad_two_step.npz"));
    let m = read_npz(&fixture("model_step_box_scene.npz"));
    let net = CConvNet::from_tensors(
        &TensorFile::read(&model("cconv-dlf.safetensors")).unwrap(),
        "",
    )
    .unwrap();
    let sample = Sample {
        pos0: m["pos0"].vec3(),
        vel0: m["vel0"].vec3(),
        pos1: z["gt_pos1"].vec3(),
        pos2: z["gt_pos2"].vec3(),
        walls: micelle_core::Walls {
            pos: m["box"].vec3(),
            normals: m["box_normals"].vec3(),
        },
        ..Sample::default()
    };
    let mut grad = net.zeros_like();
    let loss = two_step_loss(&net, &sample, 1.0, &mut grad).total();
    approx::assert_relative_eq!(loss, z["total_loss"].data[0], max_relative = 1e-5);
    for (name, shape, g) in grad.named_params() {
        let want = &z[&format!("grad/{name}")];
        assert_eq!(want.shape, shape, "{name}");
        let e = max_rel(&g, &want.data);
        eprintln!("grad {name}: max rel {e:.2e}");
        assert!(e < 1e-4, "grad {name}: {e:e}");
    }
}
