//! The safe wrapper against small scenes with known answers.

use std::sync::Arc;

use fact_mujoco::{Data, MjError, Model, ObjKind};

const PENDULUM: &str = r#"
<mujoco>
  <option timestep="0.001" gravity="0 0 -9.81"/>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1" rgba="0.2 0.4 0.6 1"/>
    <body name="link" pos="0 0 1">
      <joint name="hinge" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.02" mass="1"/>
      <site name="tip" pos="0.5 0 0"/>
      <body name="tool" pos="0.5 0 0">
        <site name="ft" pos="0 0 0"/>
        <geom type="box" size="0.01 0.01 0.01" mass="0.25"/>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="hinge" gear="1"/></actuator>
  <sensor>
    <force name="ft_force" site="ft"/>
    <torque name="ft_torque" site="ft"/>
  </sensor>
</mujoco>
"#;

fn pendulum() -> Data {
    let model = Arc::new(Model::from_xml(PENDULUM).expect("pendulum compiles"));
    Data::new(model).unwrap()
}

#[test]
fn version_matches_the_bindings() {
    assert!(
        fact_mujoco::version_string().starts_with("4.0"),
        "{}",
        fact_mujoco::version_string()
    );
}

#[test]
fn bad_xml_reports_mujocos_message() {
    let err = Model::from_xml("<mujoco><worldbody><body><geom type='sphere'/>").unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, MjError::Load(_)), "{msg}");
    assert!(
        msg.to_lowercase().contains("xml") || msg.contains("line"),
        "{msg}"
    );
    let err =
        Model::from_xml("<mujoco><worldbody><geom type='sphere' size='-1'/></worldbody></mujoco>")
            .unwrap_err();
    assert!(matches!(err, MjError::Load(_)), "{err}");
    let err = Model::from_xml(r#"<mujoco><worldbody><geom type="box" size="1 1 1" material="nope"/></worldbody></mujoco>"#)
        .unwrap_err();
    assert!(
        err.to_string().contains("nope") || err.to_string().contains("material"),
        "{err}"
    );
}

#[test]
fn names_and_sensors() {
    let d = pendulum();
    let m = d.model();
    assert_eq!(m.nq(), 1);
    assert_eq!(m.nu(), 1);
    let site = m.id(ObjKind::Site, "tip").unwrap();
    assert_eq!(m.name(ObjKind::Site, site).as_deref(), Some("tip"));
    assert!(matches!(
        m.id(ObjKind::Body, "missing"),
        Err(MjError::NoSuchName { .. })
    ));
    let f = m.sensor("ft_force").unwrap();
    let t = m.sensor("ft_torque").unwrap();
    assert_eq!((f.dim, t.dim), (3, 3));
    assert!(m.sensor("nope").is_err());
}

#[test]
fn force_sensor_reads_the_held_weight_at_rest() {
    let mut d = pendulum();
    // Hold the arm horizontal with the actuator (gravity compensation) and read the tool's weight.
    d.forward();
    d.ctrl_mut()[0] = d.qfrc_bias()[0];
    d.forward();
    let slot = d.model().sensor("ft_force").unwrap();
    let fz = d.sensordata()[slot.adr + 2];
    let w: f64 = 0.25 * 9.81;
    assert!((fz.abs() - w).abs() < 1e-6, "fz {fz} vs weight {w}");
}

#[test]
fn jacobian_matches_finite_differences() {
    let mut d = pendulum();
    d.qpos_mut()[0] = 0.3;
    d.forward();
    let site = d.model().id(ObjKind::Site, "tip").unwrap();
    let mut jp = vec![0.0; 3];
    let mut jr = vec![0.0; 3];
    d.jac_site(site, &mut jp, &mut jr).unwrap();
    let p0 = d.site_pos(site);
    let h = 1e-6;
    d.qpos_mut()[0] += h;
    d.forward();
    let p1 = d.site_pos(site);
    for k in 0..3 {
        let fd = (p1[k] - p0[k]) / h;
        assert!(
            (fd - jp[k]).abs() < 1e-5,
            "axis {k}: fd {fd} vs jac {}",
            jp[k]
        );
    }
    assert!((jr[1] - 1.0).abs() < 1e-12, "hinge about y: {jr:?}");
    assert!(d.jac_site(site, &mut [0.0; 2], &mut jr).is_err());
}

#[test]
fn mass_matrix_bias_and_solve_agree_with_physics() {
    let mut d = pendulum();
    d.forward();
    let mut m = vec![0.0; 1];
    d.full_m(&mut m).unwrap();
    // Rod of 1 kg, 0.5 m (plus capsule caps) and a 0.25 kg box at 0.5 m: I is about
    // 0.25 / 3 + 0.0625 kg m^2.
    assert!(m[0] > 0.14 && m[0] < 0.16, "M = {}", m[0]);
    let mut x = vec![0.0; 1];
    d.solve_m(&mut x, &[2.0], 1).unwrap();
    assert!((x[0] * m[0] - 2.0).abs() < 1e-9);
    // Gravity compensation through the motor holds the arm still.
    for _ in 0..500 {
        d.step1();
        let bias = d.qfrc_bias()[0];
        d.ctrl_mut()[0] = bias;
        d.step2();
    }
    assert!(d.qpos()[0].abs() < 1e-6, "drifted to {}", d.qpos()[0]);
    assert!((d.time() - 0.5).abs() < 1e-9);
    assert!(!d.diverged());
    // Without it the arm falls.
    d.ctrl_mut()[0] = 0.0;
    for _ in 0..200 {
        d.step();
    }
    assert!(d.qpos()[0] > 0.05, "{}", d.qpos()[0]);
}

#[test]
fn rays_hit_the_floor_at_the_expected_distance() {
    let mut d = pendulum();
    d.forward();
    let dirs = [0.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.28, 0.0, -0.96];
    let mut geom = [0i32; 3];
    let mut dist = [0.0; 3];
    let mut normal = [0.0; 9];
    d.multi_ray(
        [0.0, 0.2, 2.0],
        &dirs,
        None,
        10.0,
        &mut geom,
        &mut dist,
        Some(&mut normal),
    )
    .unwrap();
    let floor = d.model().id(ObjKind::Geom, "floor").unwrap() as i32;
    assert_eq!(geom[0], floor);
    assert!((dist[0] - 2.0).abs() < 1e-9, "{}", dist[0]);
    assert_eq!(geom[1], -1);
    assert!(dist[1] < 0.0);
    assert!((dist[2] - 2.0 / 0.96).abs() < 1e-9, "{}", dist[2]);
    assert!((normal[2] - 1.0).abs() < 1e-9, "{normal:?}");
    let rgba = d.model().geom_rgba(floor as usize);
    assert!((rgba[2] - 0.6).abs() < 1e-6);
}

#[test]
fn applied_body_force_shows_in_the_sensor() {
    let mut d = pendulum();
    let tool = d.model().id(ObjKind::Body, "tool").unwrap();
    d.xfrc_applied_mut()[6 * tool + 2] = 5.0;
    d.forward();
    // Hold the arm still against gravity and the pushed tool (torque about y at 0.5 m).
    d.ctrl_mut()[0] = d.qfrc_bias()[0] + 0.5 * 5.0;
    d.forward();
    assert!(d.qacc()[0].abs() < 1e-9, "qacc {}", d.qacc()[0]);
    let slot = d.model().sensor("ft_force").unwrap();
    let fz = d.sensordata()[slot.adr + 2];
    let w: f64 = 0.25 * 9.81;
    assert!((fz.abs() - (w - 5.0).abs()).abs() < 1e-6, "fz {fz}");
}
