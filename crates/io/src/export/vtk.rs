//! Legacy VTK (file format version 3.0, binary, big-endian): an unstructured grid
//! of `VTK_VERTEX` cells with `velocity` (vectors) and `speed` (scalars) point data,
//! which ParaView shows as points directly (no glyph filter needed).

fn put_be(out: &mut Vec<u8>, values: impl Iterator<Item = f32>) {
    for v in values {
        out.extend_from_slice(&v.to_be_bytes());
    }
}

/// The bytes of a legacy binary VTK file with positions and velocities.
pub fn encode(pos: &[[f32; 3]], vel: &[[f32; 3]]) -> Vec<u8> {
    let n = pos.len();
    let mut out = Vec::with_capacity(n * 40 + 512);
    out.extend_from_slice(format!("# vtk DataFile Version 3.0\nmicelle particles (m, m/s)\nBINARY\nDATASET UNSTRUCTURED_GRID\nPOINTS {n} float\n").as_bytes());
    put_be(&mut out, pos.iter().flatten().copied());
    out.extend_from_slice(format!("\nCELLS {n} {}\n", 2 * n).as_bytes());
    for i in 0..n as i32 {
        out.extend_from_slice(&1i32.to_be_bytes());
        out.extend_from_slice(&i.to_be_bytes());
    }
    out.extend_from_slice(format!("\nCELL_TYPES {n}\n").as_bytes());
    for _ in 0..n {
        // VTK_VERTEX
        out.extend_from_slice(&1i32.to_be_bytes());
    }
    out.extend_from_slice(format!("\nPOINT_DATA {n}\nVECTORS velocity float\n").as_bytes());
    put_be(&mut out, vel.iter().flatten().copied());
    out.extend_from_slice(b"\nSCALARS speed float 1\nLOOKUP_TABLE default\n");
    put_be(
        &mut out,
        vel.iter()
            .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()),
    );
    out.push(b'\n');
    out
}
