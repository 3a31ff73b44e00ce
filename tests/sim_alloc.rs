//! Stepping a rig allocates nothing (the daemon runs it in real time).

use piflow::sim::{NoiseLevel, Rig, Scenario, TextureSpec, Trajectory};

mod common;
use common::alloc_counter::allocations;

#[test]
fn stepping_allocates_nothing() {
    // The counter sees an allocation.
    let before = allocations();
    drop(std::hint::black_box(Vec::<u8>::with_capacity(8)));
    assert_eq!(allocations() - before, 1);
    for (trajectory, noise) in [
        (Trajectory::Flight, NoiseLevel::Harsh),
        (Trajectory::Squares, NoiseLevel::None),
    ] {
        let scenario = Scenario {
            trajectory,
            texture: TextureSpec::Procedural,
            duration_s: 2.0,
            // Still for the first second, then moving: both are covered.
            rest_s: 1.0,
            noise,
            width: 160,
            height: 120,
            ..Scenario::default()
        };
        let mut rig = Rig::new(&scenario).expect("rig");
        let before = allocations();
        let mut frames = 0;
        while let Some(step) = rig.step() {
            frames += step.frame.len().min(1);
        }
        let allocated = allocations() - before;
        assert_eq!(frames, 60);
        assert_eq!(
            allocated, 0,
            "{trajectory}/{noise}: allocations while stepping"
        );
    }
}
