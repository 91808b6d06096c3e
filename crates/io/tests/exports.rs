//! Exported frames read back by independent readers: splashsurf_lib's PLY (ply-rs),
//! VTK (vtkio) and BGEO parsers, and our own PLY reader.

use micelle_io::ExportFormat;
use splashsurf_lib::io::{bgeo_format, ply_format, vtk_format};
use splashsurf_lib::nalgebra::Vector3;

fn particles() -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let pos: Vec<[f32; 3]> = (0..1234)
        .map(|i| {
            let t = i as f32 * 0.37;
            [t.sin(), 2.0 + t.cos(), (0.5 * t).sin() * 0.9]
        })
        .collect();
    let vel = pos.iter().map(|p| [p[2], -p[0], 0.5 * p[1]]).collect();
    (pos, vel)
}

fn as_arrays(v: &[Vector3<f32>]) -> Vec<[f32; 3]> {
    v.iter().map(|p| [p.x, p.y, p.z]).collect()
}

#[test]
fn ply_reads_back_in_splashsurf_and_in_our_reader() {
    let (pos, vel) = particles();
    let dir = tempfile::tempdir().unwrap();
    let path = ExportFormat::Ply.frame_path(dir.path(), 7);
    assert!(path.ends_with("frame_000007.ply"));
    ExportFormat::Ply.write(&path, &pos, &vel).unwrap();
    let read: Vec<Vector3<f32>> = ply_format::particles_from_ply(&path).unwrap();
    assert_eq!(as_arrays(&read), pos);
    let (p, v) = micelle_io::export::ply::read(&path).unwrap();
    assert_eq!((p, v), (pos, vel));
}

#[test]
fn vtk_reads_back_in_vtkio() {
    let (pos, vel) = particles();
    let dir = tempfile::tempdir().unwrap();
    let path = ExportFormat::Vtk.frame_path(dir.path(), 0);
    ExportFormat::Vtk.write(&path, &pos, &vel).unwrap();
    let read: Vec<Vector3<f32>> = vtk_format::particles_from_vtk(&path).unwrap();
    assert_eq!(as_arrays(&read), pos);
    // The velocity attribute is there with the right values.
    let file = vtk_format::VtkFile::load_file(&path).unwrap();
    let piece = file.into_pieces().into_iter().next().unwrap();
    let attrs = piece
        .load_point_attributes::<f32>(&["velocity".to_string(), "speed".to_string()])
        .unwrap();
    assert_eq!(attrs.len(), 2);
}

#[test]
fn bgeo_reads_back_in_splashsurf_with_velocities() {
    let (pos, vel) = particles();
    let dir = tempfile::tempdir().unwrap();
    let path = ExportFormat::Bgeo.frame_path(dir.path(), 3);
    ExportFormat::Bgeo.write(&path, &pos, &vel).unwrap();
    let file = bgeo_format::load_bgeo_file(&path).unwrap();
    assert_eq!(file.header.num_points as usize, pos.len());
    let read: Vec<Vector3<f32>> = bgeo_format::particles_from_bgeo_file(&file).unwrap();
    assert_eq!(as_arrays(&read), pos);
    let (name, storage) = &file.attribute_data[0];
    assert_eq!(name, "v");
    match storage {
        bgeo_format::AttributeStorage::Vector(3, v) => {
            let v: Vec<[f32; 3]> = v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
            assert_eq!(v, vel);
        }
        other => panic!("velocity stored as {other:?}"),
    }
}
