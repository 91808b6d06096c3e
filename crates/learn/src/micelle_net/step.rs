//! The Micelle net's step, forward and backward side by side (docs/method.md §4):
//! gridding, the layers over the micelles, the position and scale heads.

use super::*;

impl MicelleNet {
    /// One step from (x, v); `scales` are the previous step's predictions (None on
    /// the first frame and in training: exact velocity-entropy gridding of (x*, v*)).
    pub fn step(
        &self,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
        walls: &PointGrid,
        scales: Option<&[u8]>,
    ) -> MicelleStep {
        let (dt, g) = (self.dt, self.gravity);
        let (xs, vs) = explicit_step(pos, vel, dt, g);
        let t0 = Instant::now();
        let micelles = self.grid(&xs, &vs, box_pos, scales);
        let t1 = Instant::now();
        let cfg = ConvConfig::default();
        let r = self.radius();
        let (mg, wall_geom, fluid_geom) = profile::timed(Stage::SearchGeometry, || {
            (
                MCConvGeometry::build(
                    &xs,
                    &micelles,
                    &ConvConfig {
                        normalize: self.normalize_micelles,
                        ..cfg
                    },
                ),
                ConvGeometry::from_grid(walls, box_pos, &xs, Radius::Fixed(r), &cfg),
                (self.fluid_conv0 == FluidConv0::Particle).then(|| {
                    let r0 = self.fluid_conv0_radius.unwrap_or(r);
                    ConvGeometry::build(&xs, &xs, Radius::Fixed(r0), &cfg)
                }),
            )
        });
        let t2 = Instant::now();
        let f: Vec<f32> = vs.iter().flat_map(|v| [1.0, v[0], v[1], v[2]]).collect();
        let normals = box_normals.as_flattened();
        let fw = self.forward(&mg, &wall_geom, fluid_geom.as_ref(), normals, &f);
        let classes = self.scale_head.cout;
        let scales: Vec<u8> = fw.logits.chunks_exact(classes).map(argmax).collect();
        let (new_pos, new_vel) = corrected_step(pos, &xs, &fw.h3, dt);
        let delta2 = position_correction(&fw.h3b);
        let t3 = Instant::now();
        MicelleStep {
            pos: new_pos,
            vel: new_vel,
            delta2,
            scales,
            micelles,
            seconds: {
                let mut st = Stages::default();
                st.add("gridding", (t1 - t0).as_secs_f64());
                st.add("search_geometry", (t2 - t1).as_secs_f64());
                st.add("network", (t3 - t2).as_secs_f64());
                st.add("network.obstacle_conv", fw.seconds.0);
                st.add("network.micelle_layers", fw.seconds.1);
                st
            },
            trace: MicelleTrace {
                pos_pred: xs,
                fluid_feats: F32.adopt(f, 4),
                h: fw.h,
                logits: fw.logits,
                micelle_geometry: mg,
                wall_geometry: wall_geom,
                fluid_geometry: fluid_geom,
                wall_columns: fw.wall_columns,
                fluid_columns: fw.fluid_columns,
            },
        }
    }

    /// The network on fixed geometry: layer 0 from the wall normals and the
    /// fluid features `f` = [1, v*] (n × 4) — its fluid conv at the particles
    /// over `fluid_geom` when given, else at the micelles — the three M-CConv
    /// layers, both heads.
    pub fn forward(
        &self,
        mg: &MCConvGeometry,
        wall_geom: &ConvGeometry,
        fluid_geom: Option<&ConvGeometry>,
        normals: &[f32],
        f: &[f32],
    ) -> MicelleForward {
        let n = mg.n_particles();
        let t0 = Instant::now();
        let mut wall_columns = KeptColumns::default();
        let c_obs = self.conv0_obstacle.forward_with(
            wall_geom,
            normals,
            self.precision,
            Some(&mut wall_columns),
        );
        let t1 = Instant::now();
        let mut fluid_columns = KeptColumns::default();
        let c_fl = match fluid_geom {
            Some(g) => {
                let keep = Some(&mut fluid_columns);
                self.conv0_fluid.forward_with(g, f, self.precision, keep)
            }
            None => micelle_features(&self.conv0_fluid, mg, f, self.precision),
        };
        let t2 = Instant::now();
        let mut d_fl = F32.matrix(n, 32, false);
        self.dense0.forward(f, &mut d_fl);
        let h0 = concat_layer0(&c_obs, &c_fl, &d_fl);
        F32.give_back([c_obs, c_fl]);
        drop(d_fl);
        let t3 = Instant::now();
        let a0 = relu(&h0);
        let h1 = self.layers[0].forward(mg, &a0, self.precision);
        let a1 = relu(&h1);
        let mut h2 = self.layers[1].forward(mg, &a1, self.precision);
        accumulate(&mut h2, &h1);
        let a2 = relu(&h2);
        let h3 = self.layers[2].forward(mg, &a2, self.precision);
        let h3b = match &self.bundle {
            Some(b) => F32.adopt(b.head.forward(mg, &a2, self.precision), 3),
            None => Pooled::default(),
        };
        let t4 = Instant::now();
        let mut logits = F32.matrix(n, self.scale_head.cout, false);
        self.scale_head.forward(&a2, &mut logits);
        MicelleForward {
            h: [h0, F32.adopt(h1, 64), F32.adopt(h2, 64)],
            h3,
            h3b,
            logits,
            wall_columns,
            fluid_columns,
            seconds: ((t1 - t0).as_secs_f64(), (t2 - t1 + (t4 - t3)).as_secs_f64()),
        }
    }

    /// Backward of [`MicelleNet::forward`] for upstream dL/dh3 (n × 3), a
    /// bundled net's dL/dh3b (n × 3; empty: none) and dL/dlogits (n ×
    /// classes): accumulates the parameter gradients into `grad`
    /// and returns dL/df (n × 4), or nothing unless `want_df`; the particle
    /// convs of layer 0 from the columns their forward kept. Positions inside the convolutions
    /// and the micelles get no gradient, as in CConv (docs/cconv_spec.md §2.7).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        mg: &MCConvGeometry,
        (wall_geom, wall_columns): (&ConvGeometry, &KeptColumns),
        fluid: Option<(&ConvGeometry, &KeptColumns)>,
        normals: &[f32],
        f: &[f32],
        h: &[Pooled<f32>; 3],
        (dh3, dh3b): (&[f32], &[f32]),
        g_logits: &[f32],
        grad: &mut MicelleNet,
        want_df: bool,
    ) -> Vec<f32> {
        // Heads: h3 = MCConv3(a2), h3b = Bundle(a2), logits = Dense(a2), a2 = relu h2.
        let a2 = relu(&h[2]);
        let p = self.precision;
        let mut dh2 = self.layers[2].backward(mg, &a2, dh3, &mut grad.layers[2], p);
        if let (Some(b), Some(gb)) = (&self.bundle, &mut grad.bundle)
            && !dh3b.is_empty()
        {
            let d = b.head.backward(mg, &a2, dh3b, &mut gb.head, p);
            accumulate_pooled(&mut dh2, d);
        }
        let dl = self
            .scale_head
            .backward(&a2, g_logits, &mut grad.scale_head);
        accumulate_pooled(&mut dh2, dl);
        relu_backward(&mut dh2, &h[2]);
        // h2 = MCConv2(relu h1) + h1
        let a1 = relu(&h[1]);
        let mut dh1 = self.layers[1].backward(mg, &a1, &dh2, &mut grad.layers[1], p);
        relu_backward(&mut dh1, &h[1]);
        accumulate(&mut dh1, &dh2);
        // h1 = MCConv1(relu h0)
        let a0 = relu(&h[0]);
        let mut dh0 = self.layers[0].backward(mg, &a0, &dh1, &mut grad.layers[0], p);
        relu_backward(&mut dh0, &h[0]);
        let [d_obs, d_cfl, d_dfl] = split_layer0(&dh0);
        drop((a0, a1, a2));
        F32.give_back([dh0, dh1, dh2]);
        self.conv0_obstacle.backward(
            wall_geom,
            normals,
            &d_obs,
            &mut grad.conv0_obstacle,
            false,
            p,
            Some(wall_columns),
        );
        let cfl = &mut grad.conv0_fluid;
        let mut df = match fluid {
            Some((g, kept)) => self
                .conv0_fluid
                .backward(g, f, &d_cfl, cfl, want_df, p, Some(kept)),
            None => micelle_features_backward(&self.conv0_fluid, mg, f, &d_cfl, cfl, want_df, p),
        };
        let d_dense = self.dense0.backward(f, &d_dfl, &mut grad.dense0);
        if want_df {
            accumulate(&mut df, &d_dense);
        }
        F32.give_back([d_dense]);
        df
    }

    /// Backward pass of one step: given dL/dx_out (n × 3), a bundled net's
    /// dL/dΔ₂ (n × 3; empty: none) and dL/dlogits accumulates the parameter
    /// gradients into `grad` and returns dL/dv* (n × 3) (nothing unless
    /// `want_dv`).
    #[allow(clippy::too_many_arguments)]
    pub fn step_backward(
        &self,
        out: &MicelleStep,
        box_normals: &[[f32; 3]],
        g_out: &[[f32; 3]],
        g_delta2: &[[f32; 3]],
        g_logits: &[f32],
        grad: &mut MicelleNet,
        want_dv: bool,
    ) -> Vec<[f32; 3]> {
        let t = &out.trace;
        let dh3 = correction_backward(g_out);
        let dh3b = correction_backward(g_delta2);
        let normals = box_normals.as_flattened();
        let df = self.backward(
            &t.micelle_geometry,
            (&t.wall_geometry, &t.wall_columns),
            t.fluid_geometry.as_ref().map(|g| (g, &t.fluid_columns)),
            normals,
            &t.fluid_feats,
            &t.h,
            (&dh3, &dh3b),
            g_logits,
            grad,
            want_dv,
        );
        let dv = df.chunks_exact(4).map(|r| [r[1], r[2], r[3]]).collect();
        F32.give_back([df]);
        dv
    }

    /// The loss weights of docs/cconv_spec.md §3.3: fluid neighbours of each particle at x*
    /// within the CConv radius (self excluded), by the ordinary radius search —
    /// only training needs it (docs/method.md §4).
    pub(super) fn fluid_counts(pos_pred: &[[f32; 3]]) -> Vec<f32> {
        profile::timed(Stage::SearchGeometry, || {
            count_within(
                pos_pred,
                SearchParams::new(radius_of_extent(DLF_EXTENT)).ignore_query_point(true),
            )
            .into_iter()
            .map(|c| c as f32)
            .collect()
        })
    }

    /// The micelles of a step's (x*, v*) in the container of wall particles
    /// `walls`: by `scales` (docs/method.md §6) or, without, by velocity entropy
    /// (§2).
    fn grid(
        &self,
        xs: &[[f32; 3]],
        vs: &[[f32; 3]],
        walls: &[[f32; 3]],
        scales: Option<&[u8]>,
    ) -> Micelles {
        let root = Root::new(self.root, walls);
        profile::timed(Stage::Gridding, || match scales {
            Some(s) => grid_by_scales(xs, s, &self.scale_gridding, root),
            None => grid_by_velocity_entropy(xs, vs, &self.gridding, root),
        })
    }

    /// The micelles a step from (x, v) runs on: [`MicelleNet::grid`] of its
    /// explicit step.
    pub fn micelles(
        &self,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        walls: &[[f32; 3]],
        scales: Option<&[u8]>,
    ) -> Micelles {
        let (xs, vs) = explicit_step(pos, vel, self.dt, self.gravity);
        self.grid(&xs, &vs, walls, scales)
    }

    /// Scale labels of a ground-truth frame in a container with wall particles
    /// `walls`: the leaf depths of the exact gridding of its own (x*, v*)
    /// (docs/method.md §5).
    pub fn labels(&self, pos: &[[f32; 3]], vel: &[[f32; 3]], walls: &[[f32; 3]]) -> Vec<u8> {
        self.micelles(pos, vel, walls, None).label
    }
}

fn argmax(l: &[f32]) -> u8 {
    l.iter()
        .enumerate()
        .fold((0usize, f32::NEG_INFINITY), |b, (k, &v)| {
            if v > b.1 { (k, v) } else { b }
        })
        .0 as u8
}
