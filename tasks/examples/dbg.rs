use tasks::task::*;
use tasks::EnvConfig;
fn main() {
    let seed: u64 = std::env::args().nth(1).unwrap().parse().unwrap();
    let mut env = TaskEnv::new(TaskName::Pour, Variant::InDistribution, EnvConfig { cameras: vec![], ..Default::default() }, Catalog::builtin()).unwrap();
    env.reset(seed).unwrap();
    let mut ex = env.expert();
    for t in 0..170 {
        let ph = ex.phase();
        let a = ex.act();
        let ts = env.step(&a).unwrap();
        let sim = env.env().sim();
        let c = sim.id(mujoco_rs::wrappers::mj_model::MjtObjBase::mjOBJ_BODY, "body", "container").unwrap();
        let p = sim.body_pose(c);
        let b = sim.id(mujoco_rs::wrappers::mj_model::MjtObjBase::mjOBJ_BODY, "body", "bowl").unwrap();
        let bp = sim.body_pose(b).pos;
        let beans: Vec<String> = (0..3).map(|k| { let id = sim.id(mujoco_rs::wrappers::mj_model::MjtObjBase::mjOBJ_BODY, "body", &format!("bean_{k}")).unwrap(); let q = sim.body_pose(id).pos; format!("({:.2},{:.2},{:.2})", q[0]-bp[0], q[1]-bp[1], q[2]-bp[2]) }).collect();
        if t % 5 == 0 { println!("{t} {ph} c=({:.3},{:.3},{:.3}) axisz={:.2} bowl=({:.2},{:.2}) stages={:?} beans {:?} {}", p.pos[0], p.pos[1], p.pos[2], p.rot[8], bp[0], bp[1], env.progress().stages, beans, ts.success); }
        if ts.step_type == tasks::StepType::Last { break; }
    }
}
