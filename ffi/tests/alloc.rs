//! Heap allocations of the per-frame C entry points after warm-up, counted by a global allocator
//! around calls of the `extern "C"` functions (the same symbols a C program calls).
//!
//! After warm-up, `tt_session_set_input`, `tt_session_set_task` and `tt_session_step` must not
//! allocate (the controller runs on the runtime's preallocated lean engine).

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use tasktokens::*;

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator, counting allocations and reallocations.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn count<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    let r = f();
    (r, ALLOCATIONS.load(Ordering::SeqCst) - before)
}

fn ok(s: tt_status) {
    assert_eq!(s, TT_OK, "status {s}");
}

#[test]
fn allocations_per_frame_after_warm_up() {
    const CHARS: u32 = 4;
    const WARM_UP: usize = 10;
    const FRAMES: usize = 200;
    let dir = common::scratch("alloc");
    let m = common::write_models(&dir);
    let path = |p: &std::path::Path| std::ffi::CString::new(p.to_str().unwrap()).unwrap();
    // SAFETY: every pointer below is valid for the call, as the API requires.
    unsafe {
        let mut bfm = std::ptr::null();
        ok(tt_bfm_load_file(path(&m.bfm).as_ptr(), &mut bfm));
        let (mut dir_enc, mut reach_enc) = (std::ptr::null(), std::ptr::null());
        ok(tt_task_encoder_load_file(
            bfm,
            path(&m.direction).as_ptr(),
            &mut dir_enc,
        ));
        ok(tt_task_encoder_load_file(
            bfm,
            path(&m.reach).as_ptr(),
            &mut reach_enc,
        ));
        let mut info = tt_bfm_info {
            size: size_of::<tt_bfm_info>() as u32,
            ..Default::default()
        };
        ok(tt_bfm_get_info(bfm, &mut info));
        let mut opts = tt_session_default_options();
        opts.max_characters = CHARS;
        let mut s = std::ptr::null_mut();
        ok(tt_session_create(bfm, &opts, &mut s));
        let (mut t0, mut t1) = (0, 0);
        ok(tt_session_add_task(s, dir_enc, &mut t0));
        ok(tt_session_add_task(s, reach_enc, &mut t1));
        let n = info.body_count as usize;
        let bodies: Vec<tt_body_state> = (0..n)
            .map(|i| tt_body_state {
                position: [0.01 * i as f32, 0.0, 0.9 + 0.03 * i as f32],
                rotation: [0.0, 0.0, 0.0, 1.0],
                linear_velocity: [1.0, 0.0, 0.0],
                angular_velocity: [0.0; 3],
            })
            .collect();
        let mut ids = [0u32; CHARS as usize];
        for (c, id) in ids.iter_mut().enumerate() {
            ok(tt_session_add_character(
                s,
                bodies.as_ptr(),
                n as u32,
                c as u64,
                id,
            ));
            ok(tt_session_set_task(s, *id, t0 as i32));
        }
        let len = CHARS * info.action_size;
        let (mut means, mut pd, mut sampled) = (
            vec![0f32; len as usize],
            vec![0f32; len as usize],
            vec![0f32; len as usize],
        );
        let obs = [1.0f32, 0.0, 1.5];
        let (mut input_allocs, mut task_allocs, mut step_allocs) = (0, 0, Vec::new());
        for frame in 0..WARM_UP + FRAMES {
            let ((), a) = count(|| {
                if frame % 20 == 0 {
                    let t = if (frame / 20) % 2 == 0 { t1 } else { t0 };
                    ok(tt_session_set_task(s, ids[0], t as i32));
                }
            });
            let ((), b) = count(|| {
                for id in ids {
                    ok(tt_session_set_input(
                        s,
                        id,
                        bodies.as_ptr(),
                        n as u32,
                        0.0,
                        obs.as_ptr(),
                        3,
                    ));
                }
            });
            let ((), c) = count(|| {
                ok(tt_session_step(
                    s,
                    std::ptr::null(),
                    means.as_mut_ptr(),
                    pd.as_mut_ptr(),
                    sampled.as_mut_ptr(),
                    len,
                ))
            });
            if frame >= WARM_UP {
                task_allocs += a;
                input_allocs += b;
                step_allocs.push(c);
            }
        }
        tt_session_free(s);
        tt_task_encoder_free(dir_enc);
        tt_task_encoder_free(reach_enc);
        tt_bfm_free(bfm);

        let total: usize = step_allocs.iter().sum();
        let (min, max) = (
            *step_allocs.iter().min().unwrap(),
            *step_allocs.iter().max().unwrap(),
        );
        println!(
            "allocations after {WARM_UP} warm-up frames, over {FRAMES} frames of {CHARS} \
             characters with task switches: tt_session_set_task {task_allocs}, \
             tt_session_set_input {input_allocs}, tt_session_step {total} ({:.1} per step, \
             min {min}, max {max})",
            total as f64 / FRAMES as f64
        );
        assert_eq!(task_allocs, 0, "tt_session_set_task allocates");
        assert_eq!(input_allocs, 0, "tt_session_set_input allocates");
        assert_eq!(total, 0, "tt_session_step allocates");
    }
}
