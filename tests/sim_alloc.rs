//! Stepping a rig allocates nothing (the daemon runs it in real time).

use piflow::sim::{NoiseLevel, Rig, Scenario, TextureSpec, Trajectory};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Counts the allocations made by threads that opted in.
struct CountingAllocator;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by `System` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn stepping_allocates_nothing() {
    // The counter sees an allocation.
    COUNTING.with(|c| c.set(true));
    drop(std::hint::black_box(Vec::<u8>::with_capacity(8)));
    COUNTING.with(|c| c.set(false));
    assert_eq!(ALLOCATIONS.swap(0, Ordering::Relaxed), 1);
    for (trajectory, noise) in [
        (Trajectory::Flight, NoiseLevel::Harsh),
        (Trajectory::Squares, NoiseLevel::None),
    ] {
        let scenario = Scenario {
            trajectory,
            texture: TextureSpec::Procedural,
            duration_s: 2.0,
            noise,
            width: 160,
            height: 120,
            ..Scenario::default()
        };
        let mut rig = Rig::new(&scenario).expect("rig");
        COUNTING.with(|c| c.set(true));
        let mut frames = 0;
        while let Some(step) = rig.step() {
            frames += step.frame.len().min(1);
        }
        COUNTING.with(|c| c.set(false));
        assert_eq!(frames, 60);
        assert_eq!(
            ALLOCATIONS.swap(0, Ordering::Relaxed),
            0,
            "{trajectory}/{noise}: allocations while stepping"
        );
    }
}
