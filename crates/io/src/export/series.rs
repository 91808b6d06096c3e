//! ParaView's file series (`<name>.<ext>.series`): a JSON list of per-frame files
//! and their times, so that a folder of frames opens as one animated data set.
//! `{"file-series-version": "1.0", "files": [{"name": ..., "time": ...}, ...]}`,
//! names relative to the series file, times in seconds.

use std::path::{Path, PathBuf};

/// The series file of per-frame files named `<stem>_<frame>.<ext>` (or
/// `frame_<frame>.<ext>`) in `dir`: `dir/<stem>.<ext>.series`.
pub fn series_path(dir: &Path, stem: &str, extension: &str) -> PathBuf {
    dir.join(format!("{stem}.{extension}.series"))
}

/// The series JSON of `files` (file name, time in s), in the order given.
pub fn encode(files: &[(String, f64)]) -> String {
    let mut s = String::from("{\n  \"file-series-version\": \"1.0\",\n  \"files\": [\n");
    for (k, (name, time)) in files.iter().enumerate() {
        let name = name.replace('\\', "\\\\").replace('"', "\\\"");
        let sep = if k + 1 < files.len() { "," } else { "" };
        s.push_str(&format!(
            "    {{ \"name\": \"{name}\", \"time\": {time} }}{sep}\n"
        ));
    }
    s.push_str("  ]\n}\n");
    s
}

/// Writes the series of `files` (paths in the series file's folder, with their
/// times) to `path`, atomically.
pub fn write(path: &Path, files: &[(PathBuf, f64)]) -> Result<(), crate::IoError> {
    let named: Vec<(String, f64)> = files
        .iter()
        .map(|(p, t)| {
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            (name.to_owned(), *t)
        })
        .collect();
    crate::record::write_atomic(path, encode(&named).as_bytes()).map_err(crate::IoError::from)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_series_lists_every_frame_with_its_time() {
        let dir = tempfile::tempdir().unwrap();
        let files: Vec<(PathBuf, f64)> = (0..3)
            .map(|f| (dir.path().join(format!("box_{f:06}.obj")), f as f64 * 0.02))
            .collect();
        let path = series_path(dir.path(), "box", "obj");
        write(&path, &files).unwrap();
        assert!(path.ends_with("box.obj.series"));
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(v["file-series-version"], "1.0");
        let listed = v["files"].as_array().unwrap();
        assert_eq!(listed.len(), 3);
        for (f, e) in listed.iter().enumerate() {
            assert_eq!(e["name"], format!("box_{f:06}.obj"));
            approx::assert_relative_eq!(e["time"].as_f64().unwrap(), f as f64 * 0.02);
        }
        assert_eq!(
            serde_json::from_str::<serde_json::Value>(&encode(&[])).unwrap()["files"],
            serde_json::json!([])
        );
    }
}
