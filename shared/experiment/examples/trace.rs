//! A CSV trace of a scenario run at the control rate, for looking into a run without the MCAP
//! tools: `cargo run --release -p omav-experiment --example trace -- SCENARIO [SEED] > run.csv`.
//! Columns: time, true contact flag and normal push (N, along the tool's surface normal is not
//! known here, so the contact force magnitude), the EKF's interaction force magnitude, the true
//! position and the tool tip, the disturbance estimate, the reference height and push, and
//! the true and estimated push along −z_W (a table's), with the vertical velocity.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args.next().ok_or("usage: trace SCENARIO [SEED]")?;
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1);
    let res = omav_experiment::resolve(std::path::Path::new(&path))?;
    println!("t_s,in_contact,contact_n,ekf_fi_n,x_m,y_m,z_m,tip_x_m,tip_y_m,tip_z_m,fd_x,fd_y,fd_z,ref_z_m,ref_push_n,push_wz_n,ekf_push_wz_n,vz_mps,ekf_vz_mps");
    let norm = |v: &[f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    omav_experiment::run_observed(&res, seed, &mut omav_experiment::NoSink, |v| {
        let tr = v.truth;
        let sp = res.reference.sample(v.time_s);
        // The push on a horizontal surface below: minus the world z of the force on the tool.
        let q = omav_models::math::quat_from_wxyz(&tr.q_wb);
        let push_wz = -(q * omav_models::math::v3(&tr.contact_force_b_n)).z;
        let ekf_push_wz = v.ekf.map(|e| -(e.x.q * e.x.f_i).z).unwrap_or_default();
        let (fi, fd) = v.ekf.map(|e| (e.x.f_i.norm(), [e.x.f_d.x, e.x.f_d.y, e.x.f_d.z])).unwrap_or_default();
        println!(
            "{:.3},{},{:.3},{:.3},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.3},{:.3},{:.3},{:.4},{:.3},{:.4},{:.4},{:.5},{:.5}",
            v.time_s,
            tr.in_contact,
            norm(&tr.contact_force_b_n),
            fi,
            tr.position_w_m[0],
            tr.position_w_m[1],
            tr.position_w_m[2],
            tr.tip_w_m[0],
            tr.tip_w_m[1],
            tr.tip_w_m[2],
            fd[0],
            fd[1],
            fd[2],
            sp.position_w.z,
            sp.push_n,
            push_wz,
            ekf_push_wz,
            tr.velocity_w_mps[2],
            v.ekf.map(|e| e.x.v.z).unwrap_or_default()
        );
    })?;
    Ok(())
}
