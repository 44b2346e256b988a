//! After warm-up, a controller step performs no heap allocation (counted by a global allocator).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use tasktokens_runtime::config::{BfmConfig, SMPL_BODY_NAMES};
use tasktokens_runtime::controller::{CharacterInput, Controller, Prompt, PromptTarget};
use tasktokens_runtime::observation::{BodyState, JointTarget};
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn pose(t: usize, c: usize) -> Vec<BodyState> {
    (0..SMPL_BODY_NAMES.len())
        .map(|i| BodyState {
            position: [
                0.03 * t as f32 + c as f32,
                0.01 * i as f32,
                0.9 + 0.02 * i as f32,
            ],
            rotation: [0.0, 0.0, 0.0, 1.0],
            linear_velocity: [1.0, 0.0, 0.0],
            angular_velocity: [0.0, 0.0, 0.1],
        })
        .collect()
}

#[test]
fn controller_steps_do_not_allocate_after_warm_up() {
    let bfm = BfmFile::random(BfmConfig::compact_smpl(), 1).unwrap();
    let a = TaskEncoderFile::random(&bfm, "a", 9, &[64], 2).unwrap();
    let b = TaskEncoderFile::random(&bfm, "b", 9, &[64], 3).unwrap();
    let mut ctl = Controller::new(bfm).unwrap();
    let (ta, tb) = (ctl.add_task(&a).unwrap(), ctl.add_task(&b).unwrap());
    let ids: Vec<_> = (0..4)
        .map(|c| ctl.add_character(&pose(0, c), c as u64).unwrap())
        .collect();
    ctl.set_task(ids[0], Some(ta)).unwrap();
    ctl.set_task(ids[1], Some(tb)).unwrap();
    let head = ctl.bfm().config.skeleton.body_index("Head").unwrap();
    ctl.set_prompt(
        ids[2],
        Prompt {
            targets: vec![PromptTarget {
                time_offset: 0.5,
                bodies: vec![JointTarget {
                    body: head,
                    position: Some([1.0, 0.0, 1.5]),
                    rotation: None,
                }],
                root_heading: Some(0.3),
                root_velocity: None,
            }],
            text: None,
        },
    )
    .unwrap();
    let act = ctl.bfm().config.action_size;
    let poses: Vec<Vec<Vec<BodyState>>> = (0..20)
        .map(|t| (0..4).map(|c| pose(t, c)).collect())
        .collect();
    let obs = [0.5f32, 0.0, 1.0];
    let (mut means, mut sampled) = (vec![0.0; 4 * act], vec![0.0; 4 * act]);
    let mut counts = Vec::new();
    for (t, frame) in poses.iter().enumerate() {
        if t == 10 {
            // A task switch between steps is part of the measured loop.
            ctl.set_task(ids[0], Some(tb)).unwrap();
        }
        let inputs = [
            CharacterInput {
                id: ids[0],
                bodies: &frame[0],
                ground_height: 0.0,
                task_obs: &obs,
            },
            CharacterInput {
                id: ids[1],
                bodies: &frame[1],
                ground_height: 0.0,
                task_obs: &obs,
            },
            CharacterInput {
                id: ids[2],
                bodies: &frame[2],
                ground_height: 0.0,
                task_obs: &[],
            },
            CharacterInput {
                id: ids[3],
                bodies: &frame[3],
                ground_height: 0.0,
                task_obs: &[],
            },
        ];
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        ctl.step(&inputs, &mut means, Some(&mut sampled)).unwrap();
        counts.push(ALLOCATIONS.load(Ordering::Relaxed) - before);
    }
    assert_eq!(
        &counts[2..],
        &[0; 18][..],
        "allocations per step: {counts:?}"
    );
}
