-- What a replay needs beside the episodes, the seed and the start version (`qbatch-server
-- replay`, docs/replay.md): the kernel threads of each iteration's fit and the instruction set
-- the kernel ran on (`avx512`, `avx2+fma`, `portable`). NULL for iterations recorded before.
ALTER TABLE metrics
    ADD COLUMN fit_threads BIGINT CHECK (fit_threads >= 1),
    ADD COLUMN fit_isa TEXT;
