//! A step of the engine performs no heap allocation after warm-up (counted by a global
//! allocator that counts the allocations of the current thread only).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::engine::random::{random_bfm, random_task_encoder, random_values};
use tasktokens_runtime::engine::{
    Engine, EngineOptions, GroupInput, Kernel, StepInput, WeightStorage, Workspace,
};

struct Counting;

thread_local! {
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

fn bump() {
    // `try_with` never allocates for a const-initialised thread local without destructor.
    let _ = COUNT.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: forwards to the system allocator.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        bump();
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        bump();
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        bump();
        unsafe { System.realloc(p, l, n) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

fn allocations() -> u64 {
    COUNT.with(|c| c.get())
}

#[test]
fn steps_do_not_allocate() {
    let config = BfmConfig::masked_mimic_v1();
    let bfm = random_bfm(config.clone(), 1).unwrap();
    let t0 = random_task_encoder(&bfm, "a", 9, &[512, 512, 512], 2).unwrap();
    let t1 = random_task_encoder(&bfm, "b", 12, &[512, 512, 512], 3).unwrap();
    let b = 6;
    let s = config.self_obs_size();
    let self_obs = random_values(b * s, 4);
    let spec = |k| config.token(k).unwrap().clone();
    let (hist, tp, terr) = (
        spec(TokenKind::History),
        spec(TokenKind::TargetPose),
        spec(TokenKind::Terrain),
    );
    let history = random_values(b * hist.count * hist.input_size, 5);
    let targets = random_values(b * tp.count * tp.input_size, 6);
    let tp_vis: Vec<u8> = (0..b * tp.count)
        .map(|i| (i % tp.count < 2 && i / tp.count % 2 == 0) as u8)
        .collect();
    let hist_vis: Vec<u8> = (0..b * hist.count)
        .map(|i| (i % 3 != 1 || i / hist.count == 0) as u8)
        .collect();
    let terrain = random_values(b * terr.input_size, 7);
    let tasks = [Some(0), None, Some(1), Some(0), Some(1), None];
    let task_inputs = random_values(b * 12, 8);
    // Every hardware kernel this CPU has (the portable one where there is none: at v1 size it is
    // too slow for a test otherwise, and it allocates no more than the others).
    let mut kernels: Vec<Kernel> = Kernel::ALL
        .into_iter()
        .filter(|k| k.supported() && *k != Kernel::Portable)
        .collect();
    if kernels.is_empty() {
        kernels.push(Kernel::Portable);
    }
    for (kernel, storage) in kernels
        .iter()
        .flat_map(|&k| [(k, WeightStorage::F32), (k, WeightStorage::F16)])
    {
        let engine = Engine::with_options(
            &bfm,
            &[&t0, &t1],
            EngineOptions {
                storage,
                kernel: Some(kernel),
            },
        )
        .unwrap();
        let mut workspace = Workspace::new(&engine, 8);
        let mut actions = vec![0.0; b * config.action_size];
        let groups = [
            GroupInput {
                kind: TokenKind::History,
                values: &history,
                visible: Some(&hist_vis),
            },
            GroupInput {
                kind: TokenKind::TargetPose,
                values: &targets,
                visible: Some(&tp_vis),
            },
            GroupInput {
                kind: TokenKind::Terrain,
                values: &terrain,
                visible: None,
            },
        ];
        let mut run = |batch: usize, workspace: &mut Workspace| {
            let input = StepInput {
                batch,
                self_obs: &self_obs[..batch * s],
                groups: &groups,
                tasks: &tasks[..batch],
                task_inputs: &task_inputs,
                task_input_stride: 12,
            };
            workspace
                .step(&engine, &input, &mut actions[..batch * config.action_size])
                .unwrap();
        };
        run(b, &mut workspace); // warm-up
        let before = allocations();
        for _ in 0..5 {
            run(b, &mut workspace);
        }
        let n = allocations() - before;
        assert_eq!(n, 0, "{kernel} {storage:?}: {n} allocations in 5 steps");
    }
}
