//! The Micelle net as a [`Trainable`]: its loss (docs/method.md §5), the layers
//! the optimiser updates, and its model file's tensors and settings.

use super::*;

impl Trainable for MicelleNet {
    const ARCH: &'static str = "micelle";
    type Trace = MicelleStep;

    fn layers_mut(&mut self) -> Vec<(String, Layer<'_>)> {
        let mut out = vec![
            ("conv0_fluid".to_owned(), Layer::Conv(&mut self.conv0_fluid)),
            (
                "conv0_obstacle".to_owned(),
                Layer::Conv(&mut self.conv0_obstacle),
            ),
            ("dense0_fluid".to_owned(), Layer::Dense(&mut self.dense0)),
        ];
        for (k, l) in self.layers.iter_mut().enumerate() {
            out.push((format!("conv{}", k + 1), Layer::Conv(&mut l.conv)));
            out.push((format!("dense{}", k + 1), Layer::Dense(&mut l.dense)));
        }
        out.push(("scale_head".to_owned(), Layer::Dense(&mut self.scale_head)));
        if let Some(b) = &mut self.bundle {
            out.push(("bundle_conv".to_owned(), Layer::Conv(&mut b.head.conv)));
            out.push(("bundle_dense".to_owned(), Layer::Dense(&mut b.head.dense)));
        }
        out
    }

    fn set_precision(&mut self, precision: Precision) {
        self.precision = precision;
    }

    fn dt(&self) -> f32 {
        self.dt
    }

    fn wall_radius(&self) -> f32 {
        self.radius()
    }

    /// A step on the exact gridding of its own (x*, v*), or after a first step
    /// on the gridding of that step's predicted scales (docs/method.md §5); the
    /// loss weights by the ordinary radius search.
    fn forward_step(
        &self,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        walls: &Walls,
        grid: &PointGrid,
        prev: Option<&MicelleStep>,
    ) -> TrainStep<MicelleStep> {
        let scales = match (self.train_micelles, prev) {
            (TrainMicelles::Predicted, Some(p)) => Some(&p.scales[..]),
            _ => None,
        };
        let mut o = self.step(pos, vel, &walls.pos, &walls.normals, grid, scales);
        TrainStep {
            pos: std::mem::take(&mut o.pos),
            vel: std::mem::take(&mut o.vel),
            neighbour_counts: Self::fluid_counts(&o.trace.pos_pred),
            trace: o,
        }
    }

    fn extra_loss_scale(&self, weight: f64) -> f64 {
        weight * self.lambda as f64 * 0.5
    }

    /// Four frames for a bundled net (two calls of two frames), else two.
    fn unroll_frames(&self) -> usize {
        if self.bundle.is_some() { 4 } else { 2 }
    }

    /// A bundled net trains in the loop it runs in ([`bundle::bundled_loss`]).
    fn sample_loss(&self, s: &Sample, weight: f64, grad: &mut Self) -> LossParts {
        match self.bundle {
            Some(_) => bundle::bundled_loss(self, s, weight, grad),
            None => crate::train::two_step_loss(self, s, weight, grad),
        }
    }

    /// The scale cross-entropy against the labels of the predicted frame's
    /// ground truth (docs/method.md §5).
    fn extra_loss(
        &self,
        trace: &MicelleStep,
        gt_pos: &[[f32; 3]],
        gt_vel: &[[f32; 3]],
        walls: &Walls,
        scale: f64,
    ) -> (f64, Vec<f32>) {
        cross_entropy(
            &trace.trace.logits,
            &self.labels(gt_pos, gt_vel, &walls.pos),
            self.scale_head.cout,
            scale,
        )
    }

    fn backward_step(
        &self,
        trace: &MicelleStep,
        walls: &Walls,
        g_pos: &[[f32; 3]],
        g_extra: &[f32],
        grad: &mut Self,
        want_dv: bool,
    ) -> Vec<[f32; 3]> {
        self.step_backward(trace, &walls.normals, g_pos, &[], g_extra, grad, want_dv)
    }

    fn from_tensors(file: &TensorFile) -> Result<Self, LearnError> {
        MicelleNet::from_file(file)
    }

    fn metadata(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert(
            "micelle".to_owned(),
            serde_json::to_string(&self.settings()).unwrap_or_default(),
        );
        m
    }
}
