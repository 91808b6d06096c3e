//! Output folders written as a whole: a command's results go into a temporary
//! folder beside the target, marked incomplete, and are renamed into place when
//! the command is done. So a reused `--out` never mixes two runs; a command that
//! fails removes its temporary folder, and a killed one leaves only a folder no
//! reader accepts ([`INCOMPLETE`]), which the next run replaces; an `--out` that
//! would overwrite one of the command's inputs is refused.

use crate::SimError;
use std::path::{Path, PathBuf};

/// The marker file of a folder whose run has not finished.
/// `micelle_io::Rollout::load` refuses a folder that holds it.
pub const INCOMPLETE: &str = micelle_io::rollout::INCOMPLETE_MARKER;

/// An output folder being written.
#[derive(Debug)]
pub struct OutputDir {
    target: PathBuf,
    tmp: PathBuf,
    replace: bool,
    done: bool,
}

/// `dir`'s entries, none if it does not exist.
fn entries(dir: &Path) -> Result<usize, SimError> {
    match std::fs::read_dir(dir) {
        Ok(rd) => Ok(rd.count()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
        Err(e) => Err(SimError::file(dir, e)),
    }
}

/// `p` made absolute and free of `..` where it exists (else as given, made
/// absolute), for comparing an output with the inputs.
fn absolute(p: &Path) -> PathBuf {
    std::fs::canonicalize(p).unwrap_or_else(|_| {
        std::env::current_dir()
            .map(|d| d.join(p))
            .unwrap_or_else(|_| p.to_owned())
    })
}

impl OutputDir {
    /// Starts writing `target`. Refused when `target` holds results of another
    /// run (unless `overwrite`: they are replaced when this run finishes) or
    /// when it is, or holds, one of `inputs`.
    pub fn new(target: &Path, overwrite: bool, inputs: &[&Path]) -> Result<OutputDir, SimError> {
        let name = target
            .file_name()
            .and_then(|n| n.to_str())
            .filter(|n| !n.is_empty() && *n != "." && *n != "..")
            .ok_or_else(|| {
                SimError::Input(format!(
                    "{}: --out must name a folder (not . or ..)",
                    target.display()
                ))
            })?;
        let abs = absolute(target);
        for input in inputs {
            let a = absolute(input);
            if a.starts_with(&abs) {
                return Err(SimError::Input(format!(
                    "{}: --out holds the input {}; write elsewhere",
                    target.display(),
                    input.display()
                )));
            }
        }
        if target.exists() && !target.is_dir() {
            return Err(SimError::Input(format!(
                "{}: --out is a file, not a folder",
                target.display()
            )));
        }
        let replace = entries(target)? > 0;
        if replace && !overwrite {
            return Err(SimError::Input(format!(
                "{}: holds the results of another run; pass --overwrite to replace them",
                target.display()
            )));
        }
        let parent = target
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).map_err(|e| SimError::file(parent, e))?;
        let tmp = parent.join(format!(".{name}.incomplete"));
        // A killed run's leftovers: nothing in them is kept.
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| SimError::file(&tmp, e))?;
        }
        std::fs::create_dir(&tmp).map_err(|e| SimError::file(&tmp, e))?;
        let marker = tmp.join(INCOMPLETE);
        std::fs::write(&marker, b"this run has not finished\n")
            .map_err(|e| SimError::file(&marker, e))?;
        Ok(OutputDir {
            target: target.to_owned(),
            tmp,
            replace,
            done: false,
        })
    }

    /// Where the results go while the run lasts.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// The target folder.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Where `p`, a path in [`OutputDir::path`], will be once the run is done.
    pub fn final_path(&self, p: &Path) -> PathBuf {
        p.strip_prefix(&self.tmp)
            .map(|rel| self.target.join(rel))
            .unwrap_or_else(|_| p.to_owned())
    }

    /// Ends the run: the results replace whatever the target held. Returns the
    /// target.
    pub fn finish(mut self) -> Result<PathBuf, SimError> {
        let marker = self.tmp.join(INCOMPLETE);
        std::fs::remove_file(&marker).map_err(|e| SimError::file(&marker, e))?;
        if self.target.exists() {
            if self.replace {
                std::fs::remove_dir_all(&self.target)
            } else {
                std::fs::remove_dir(&self.target)
            }
            .map_err(|e| SimError::file(&self.target, e))?;
        }
        std::fs::rename(&self.tmp, &self.target).map_err(|e| SimError::file(&self.target, e))?;
        self.done = true;
        Ok(self.target.clone())
    }
}

impl Drop for OutputDir {
    /// A run that ends without [`OutputDir::finish`] (an error) leaves nothing.
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reused_folder_is_refused_or_replaced_whole() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("run");
        let first = OutputDir::new(&out, false, &[]).unwrap();
        std::fs::write(first.path().join("a_00.msgpack.zst"), b"old").unwrap();
        std::fs::write(first.path().join("a_01.msgpack.zst"), b"old").unwrap();
        // Nothing is visible until the run is done.
        assert!(!out.exists());
        assert_eq!(first.finish().unwrap(), out);
        let e = OutputDir::new(&out, false, &[]).unwrap_err().to_string();
        assert!(
            e.contains("another run") && e.contains("--overwrite"),
            "{e}"
        );
        let second = OutputDir::new(&out, true, &[]).unwrap();
        std::fs::write(second.path().join("a_00.msgpack.zst"), b"new").unwrap();
        // Until it finishes, the old results stand untouched.
        assert_eq!(std::fs::read(out.join("a_01.msgpack.zst")).unwrap(), b"old");
        second.finish().unwrap();
        let names: Vec<String> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["a_00.msgpack.zst"]);
        assert_eq!(std::fs::read(out.join("a_00.msgpack.zst")).unwrap(), b"new");
    }

    #[test]
    fn failed_and_killed_runs_leave_nothing_readable_and_inputs_are_safe() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("run");
        let run = OutputDir::new(&out, false, &[]).unwrap();
        let tmp = run.path().to_owned();
        assert_eq!(run.final_path(&tmp.join("x.ply")), out.join("x.ply"));
        std::fs::write(tmp.join("x_00.msgpack.zst"), b"half").unwrap();
        // A killed run (no destructor) leaves the marked folder, which readers refuse…
        std::mem::forget(run);
        assert!(!out.exists() && tmp.join(INCOMPLETE).is_file());
        let e = micelle_io::Rollout::load(&tmp).unwrap_err().to_string();
        assert!(e.contains("did not finish"), "{e}");
        // …and the next run starts from nothing; a failed one removes its folder.
        let again = OutputDir::new(&out, false, &[]).unwrap();
        assert_eq!(entries(again.path()).unwrap(), 1);
        drop(again);
        assert!(!tmp.exists() && !out.exists());
        // An input inside the target, or the target itself, is refused.
        std::fs::create_dir_all(&out).unwrap();
        let input = out.join("sim_0001_00.msgpack.zst");
        std::fs::write(&input, b"ground truth").unwrap();
        for o in [&out, &d.path().to_owned()] {
            let e = OutputDir::new(o, true, &[&input]).unwrap_err().to_string();
            assert!(e.contains("holds the input"), "{e}");
        }
        assert_eq!(std::fs::read(&input).unwrap(), b"ground truth");
        // An empty existing folder is taken without --overwrite.
        let empty = d.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        OutputDir::new(&empty, false, &[])
            .unwrap()
            .finish()
            .unwrap();
        assert!(empty.is_dir());
    }
}
