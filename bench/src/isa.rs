//! The `--isa` argument of the kernel workloads: which instruction set the kernel uses.

use clap::ValueEnum;
use qbatch_core::kernel::Isa;

/// Which instruction set the kernel uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum)]
pub enum IsaChoice {
    /// The best one this CPU has.
    #[default]
    Auto,
    /// AVX-512F.
    Avx512,
    /// AVX2 with FMA.
    Avx2,
    /// Plain Rust (baseline x86-64).
    Portable,
}

impl IsaChoice {
    /// The instruction set, or an error naming what the CPU lacks.
    pub fn resolve(self) -> anyhow::Result<Isa> {
        let isa = match self {
            IsaChoice::Auto => return Ok(Isa::detect()),
            IsaChoice::Avx512 => Isa::Avx512,
            IsaChoice::Avx2 => Isa::Avx2,
            IsaChoice::Portable => Isa::Portable,
        };
        anyhow::ensure!(
            isa.is_supported(),
            "this CPU cannot run {}; it supports {:?}",
            isa.name(),
            Isa::supported()
                .iter()
                .map(|i| i.name())
                .collect::<Vec<_>>()
        );
        Ok(isa)
    }
}
