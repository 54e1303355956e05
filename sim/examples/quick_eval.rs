use std::sync::Arc;
use sim::*;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).map(|s| s.parse().unwrap()).unwrap_or(20);
    let which = args.get(2).cloned().unwrap_or("all".into());
    println!("{}", EvalReport::MARKDOWN_HEADER);
    for kind in WorldKind::ALL {
        let world = Arc::new(World::generate(kind, 0));
        let mut env = Env::new(world, EnvConfig::default());
        let t = std::time::Instant::now();
        let mut policies: Vec<Box<dyn Policy>> = vec![Box::new(Expert::default()), Box::new(StraightLine), Box::new(ClimbThenStraight::default())];
        for p in policies.iter_mut() {
            if which != "all" && p.name() != which { continue; }
            let r = evaluate(&mut env, p.as_mut(), 1000, n);
            println!("{}  ({:.1}s)", r.markdown_row(), t.elapsed().as_secs_f32());
        }
    }
}
