//! Synthetic generator speed: render one 128² view, and render + write it (PNG, npz, CSV),
//! on one thread.

use criterion::{criterion_group, criterion_main, Criterion};
use d3g_data::synth::{write_view, SceneLayout};

fn bench_synth(c: &mut Criterion) {
    let layouts: Vec<SceneLayout> = (0..8).map(|s| SceneLayout::new(0, s, 128)).collect();
    let mut view = 0u32;
    c.bench_function("synth_render_view_128", |b| {
        b.iter(|| {
            view = view.wrapping_add(1);
            layouts[view as usize % layouts.len()].view(view % 10)
        })
    });
    let dir = tempfile::tempdir().expect("temp dir");
    c.bench_function("synth_render_and_write_view_128", |b| {
        b.iter(|| {
            view = view.wrapping_add(1);
            let v = layouts[view as usize % layouts.len()].view(view % 10);
            write_view(dir.path(), view % 10, &v).expect("write")
        })
    });
    c.bench_function("synth_layout_scene_128", |b| {
        b.iter(|| {
            view = view.wrapping_add(1);
            SceneLayout::new(1, view, 128)
        })
    });
}

criterion_group!(benches, bench_synth);
criterion_main!(benches);
