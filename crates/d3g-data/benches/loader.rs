//! Training loader speed: `Dataset::get` of a cached 128² view with augmentation (what the
//! trainer calls 8 times per step), and a cold decode + resize to 128 and to 96.

use criterion::{criterion_group, criterion_main, Criterion};
use d3g_data::build::{build_manifest, BuildConfig};
use d3g_data::synth::{generate, SynthConfig};
use d3g_data::{Dataset, LoaderConfig, Split};

fn bench_loader(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    generate(
        dir.path(),
        &SynthConfig {
            scenes: 4,
            views: 4,
            size: 128,
            seed: 0,
        },
    )
    .expect("synth");
    let cfg = BuildConfig {
        seed: 0,
        verify_images: false,
        previous: None,
    };
    let manifest = build_manifest(dir.path(), &cfg, &|_, _| {})
        .expect("build")
        .manifest;
    let split = if manifest.split(Split::Train).next().is_some() {
        Split::Train
    } else {
        Split::Test
    };
    let cached = Dataset::new(
        &manifest,
        split,
        LoaderConfig {
            image_size: 128,
            augment: true,
            cache: true,
            depth: false,
            masks: false,
        },
    )
    .expect("dataset");
    let n = cached.len();
    let mut step = 0u64;
    c.bench_function("loader_get_cached_augmented_128", |b| {
        b.iter(|| {
            step += 1;
            cached.get(step as usize % n, step).expect("sample")
        })
    });
    for size in [128u32, 96] {
        let cold = Dataset::new(
            &manifest,
            split,
            LoaderConfig {
                image_size: size,
                augment: true,
                cache: false,
                depth: false,
                masks: false,
            },
        )
        .expect("dataset");
        c.bench_function(&format!("loader_get_uncached_augmented_{size}"), |b| {
            b.iter(|| {
                step += 1;
                cold.get(step as usize % n, step).expect("sample")
            })
        });
    }
}

criterion_group!(benches, bench_loader);
criterion_main!(benches);
