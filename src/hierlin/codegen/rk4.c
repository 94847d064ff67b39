/* One classical RK4 substep, written once for every C hold (plant.c's fl_hold_n, the compiled
   flight's and the plant's hold; robust.c's rb_advance, the robust law's prediction): the
   operations of hierlin/engine/hold.py's hold_interval, in its order, so that the C holds and
   the Python one give the same numbers. A statement macro: n entries of the state x (updated in
   place) from tj over h, with the scratch arrays tmp, k1..k4 (n entries each); EVAL(time, state,
   derivative) is a statement that writes the derivative and evaluates to nonzero on failure,
   upon which ON_FAIL runs (e.g. a return). Package data (hierlin.codegen.c_kernel.rk4_source). */
#ifndef HL_RK4_SUBSTEP
#define HL_RK4_SUBSTEP(n, x, tj, h, tmp, k1, k2, k3, k4, EVAL, ON_FAIL) do {           \
        int rk4_i_;                                                                    \
        if (EVAL((tj), (x), (k1))) { ON_FAIL; }                                         \
        for (rk4_i_ = 0; rk4_i_ < (n); rk4_i_++) (tmp)[rk4_i_] = (x)[rk4_i_] + (h) / 2 * (k1)[rk4_i_];  \
        if (EVAL((tj) + (h) / 2, (tmp), (k2))) { ON_FAIL; }                             \
        for (rk4_i_ = 0; rk4_i_ < (n); rk4_i_++) (tmp)[rk4_i_] = (x)[rk4_i_] + (h) / 2 * (k2)[rk4_i_];  \
        if (EVAL((tj) + (h) / 2, (tmp), (k3))) { ON_FAIL; }                             \
        for (rk4_i_ = 0; rk4_i_ < (n); rk4_i_++) (tmp)[rk4_i_] = (x)[rk4_i_] + (h) * (k3)[rk4_i_];      \
        if (EVAL((tj) + (h), (tmp), (k4))) { ON_FAIL; }                                 \
        for (rk4_i_ = 0; rk4_i_ < (n); rk4_i_++)                                        \
            (x)[rk4_i_] = (x)[rk4_i_] + (h) / 6 * ((k1)[rk4_i_] + 2 * (k2)[rk4_i_] + 2 * (k3)[rk4_i_] + (k4)[rk4_i_]); \
    } while (0)
#endif
