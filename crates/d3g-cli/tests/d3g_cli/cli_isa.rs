//! `D3G_ISA` through the binary: an unknown path, or one this CPU lacks, is refused before
//! any work starts; a path the CPU has is taken (the command then fails for its own reason).

use std::process::{Command, Output};

use d3g_model::isa::Isa;

fn plan_missing_file_with(isa: &str) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3g"))
        .args(["plan", "--prediction", "does-not-exist.json"])
        .env("D3G_ISA", isa)
        .output()
        .expect("run d3g")
}

#[test]
fn an_unknown_instruction_set_is_refused() {
    let out = plan_missing_file_with("avx3");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("D3G_ISA=avx3") && err.contains("unknown instruction set"),
        "{err}"
    );
    assert!(
        !err.contains("does-not-exist"),
        "refused before the command ran: {err}"
    );
}

#[test]
fn every_path_is_taken_where_the_cpu_has_it_and_refused_where_not() {
    for isa in Isa::ALL {
        let out = plan_missing_file_with(isa.name());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "the prediction file does not exist");
        if isa.is_supported() {
            assert!(err.contains("does-not-exist"), "{isa}: {err}");
        } else {
            eprintln!("note: this CPU lacks {isa}; checking that it is refused");
            assert!(
                err.contains("cannot run the") && err.contains("lacks"),
                "{isa}: {err}"
            );
        }
    }
}
