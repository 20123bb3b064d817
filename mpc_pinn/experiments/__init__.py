"""Experiments: the closed-loop runner, logs and metrics, compare, studies, bench, estimate."""

#: Threads for the BLAS libraries (and OpenMP) in each process that flies: one. The matrices
#: here are small, so a second thread only adds synchronisation, and on a shared machine a
#: thread that waits for a busy core stalls the control step. Set before numpy is imported
#: (the command line, each sweep worker); a value the user set is kept.
ONE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}
