//! One stage timer for every solver and network: wall-clock seconds per named
//! stage of a step, summed over steps, in the order the stages first ran. DFSPH,
//! the CConv network and the Micelle net each feed one, and `micelle bench`
//! prints them all the same way (sub-stages are named `stage.part`, and are
//! part of their stage's time, not added to it).

use serde::ser::{Serialize, SerializeMap, Serializer};
use std::time::Instant;

/// Seconds per named stage.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Stages {
    entries: Vec<(&'static str, f64)>,
}

impl Stages {
    /// Adds `seconds` to `stage`.
    pub fn add(&mut self, stage: &'static str, seconds: f64) {
        match self.entries.iter_mut().find(|(name, _)| *name == stage) {
            Some((_, s)) => *s += seconds,
            None => self.entries.push((stage, seconds)),
        }
    }

    /// Runs `f`, adding its wall time to `stage`.
    pub fn time<R>(&mut self, stage: &'static str, f: impl FnOnce() -> R) -> R {
        let t = Instant::now();
        let r = f();
        self.add(stage, t.elapsed().as_secs_f64());
        r
    }

    /// Seconds of `stage` (0 where it never ran).
    pub fn get(&self, stage: &str) -> f64 {
        self.entries
            .iter()
            .find(|(name, _)| *name == stage)
            .map_or(0.0, |e| e.1)
    }

    /// The stages and their seconds, in order.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, f64)> + '_ {
        self.entries.iter().copied()
    }

    /// Seconds of the top-level stages (sub-stages `a.b` are within theirs).
    pub fn total(&self) -> f64 {
        self.iter()
            .filter(|(name, _)| !name.contains('.'))
            .map(|e| e.1)
            .sum()
    }

    /// The seconds added since `earlier`, a copy of these stages taken before.
    pub fn since(&self, earlier: &Stages) -> Stages {
        Stages {
            entries: self
                .iter()
                .map(|(name, s)| (name, s - earlier.get(name)))
                .collect(),
        }
    }

    /// Every stage's seconds times `k` (e.g. per frame: 1 / frames).
    pub fn scaled(&self, k: f64) -> Stages {
        Stages {
            entries: self.iter().map(|(name, s)| (name, s * k)).collect(),
        }
    }
}

impl std::ops::AddAssign<&Stages> for Stages {
    fn add_assign(&mut self, other: &Stages) {
        for (name, s) in other.iter() {
            self.add(name, s);
        }
    }
}

/// A map from stage to seconds, in order.
impl Serialize for Stages {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.entries.len()))?;
        for (name, s) in &self.entries {
            map.serialize_entry(name, s)?;
        }
        map.end()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_add_up_in_order_and_sub_stages_stay_inside_theirs() {
        let mut a = Stages::default();
        a.add("search", 1.0);
        a.add("network", 2.0);
        a.add("network.convs", 1.5);
        a.add("search", 0.5);
        assert_eq!(
            a.iter().collect::<Vec<_>>(),
            [("search", 1.5), ("network", 2.0), ("network.convs", 1.5)]
        );
        assert_eq!(a.total(), 3.5);
        let before = a.clone();
        a.add("network", 1.0);
        a.add("other", 0.25);
        let d = a.since(&before);
        assert_eq!(d.get("network"), 1.0);
        assert_eq!(d.get("search"), 0.0);
        assert_eq!(d.get("other"), 0.25);
        assert_eq!(d.scaled(2.0).get("other"), 0.5);
        let mut sum = Stages::default();
        sum += &a;
        sum += &a;
        assert_eq!(sum.get("search"), 3.0);
        assert_eq!(
            serde_json::to_string(&d.scaled(4.0)).unwrap(),
            r#"{"search":0.0,"network":4.0,"network.convs":0.0,"other":1.0}"#
        );
    }
}
