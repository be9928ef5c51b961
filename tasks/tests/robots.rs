//! The other robots of cross-embodiment pretraining, as `just setup` unpacks them into
//! `third_party/robots/`: each compiles in the MuJoCo 3.17 we link, with the sizes the official
//! Python bindings (`mujoco==3.17.0`, `MjModel.from_xml_path`) report for the same file.

use std::path::PathBuf;

use mujoco_rs::wrappers::mj_model::MjModel;

fn robots_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../third_party/robots")
}

#[test]
fn every_robot_model_compiles_with_the_reference_sizes() {
    // (file, nq, nv, nu, ncam, nbody), from the Python bindings.
    let expected = [
        ("aloha/bimanual_viperx_transfer_cube.xml", 23, 22, 16, 7, 26),
        ("ur5e/ur5e.xml", 6, 6, 6, 0, 8),
        ("robotiq_2f85/2f85.xml", 8, 8, 1, 0, 15),
        ("jaco/jaco_arm.xml", 6, 6, 0, 0, 8),
        ("jaco/jaco_hand.xml", 3, 3, 0, 0, 8),
        ("panda/robot.xml", 7, 7, 7, 2, 11),
        ("panda/panda_gripper.xml", 2, 2, 2, 0, 7),
    ];
    for (file, nq, nv, nu, ncam, nbody) in expected {
        let path = robots_dir().join(file);
        let model = MjModel::from_xml(&path)
            .unwrap_or_else(|e| panic!("{}: {e} (run `just setup`)", path.display()));
        let m = model.ffi();
        assert_eq!(
            (m.nq, m.nv, m.nu, m.ncam, m.nbody),
            (nq, nv, nu, ncam, nbody),
            "{file}: (nq, nv, nu, ncam, nbody)"
        );
    }
    for licence in ["aloha", "ur5e", "robotiq_2f85", "jaco", "panda"] {
        assert!(
            robots_dir().join(licence).join("LICENSE").is_file(),
            "{licence} has its licence beside it"
        );
    }
}
