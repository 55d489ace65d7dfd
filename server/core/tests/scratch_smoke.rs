use hcg_core::*;
#[test]
fn smoke() {
    let t0 = std::time::Instant::now();
    let mut env = Env::new(0, EnvConfig::default(), &deps_dir()).unwrap();
    println!("new {:?}", t0.elapsed());
    for seed in 0..3 {
        let t0 = std::time::Instant::now();
        env.reset(seed).unwrap();
        println!("reset {:?} pixels {} objs {}", t0.elapsed(), env.info.target_pixels, env.objects().len());
        let mut pol = scripted::TopDownGrasp::new(0);
        for _ in 0..50 {
            let (a, g) = pol.act(&env);
            let t0 = std::time::Instant::now();
            let info = *env.step(&a, g).unwrap();
            println!("step {:?} {:?} a={:?} {:?} lifted {:.3} px {}", t0.elapsed(), pol.phase, a, info.termination, info.lifted_m, info.target_pixels);
            if info.done { break; }
        }
    }
}
