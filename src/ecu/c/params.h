/* The ECU's configuration: built-in defaults, a `key = value` file, and what is left
 * to PLANT_RunInfo.
 *
 * Parameters left unset (NaN) are taken from the plant's PLANT_RunInfo announcement
 * (float32 on the bus): mass, curve_v0, curve_decel, gap_ahead, gap_behind, theta1,
 * theta2. A value that is set is checked against the announcement instead, and a
 * mismatch is a FAULT. The gains default to ecu.controller.ControllerGains' defaults.
 *
 * File format: one `key = value` per line, `#` starts a comment. Numbers are read with
 * strtod (decimal or C99 hex floats; Python's repr() round-trips exactly), booleans are
 * true/false or 1/0. Unknown keys and malformed values are errors.
 */
#ifndef RB_PARAMS_H
#define RB_PARAMS_H

#include <stdbool.h>

#include "law.h"

typedef struct rb_params {
    int carriage;             /* k, 1-based (0: not set) */
    int cycle_period_us;      /* checked against PLANT_Control.CyclePeriod */
    double dt;                /* control period the law uses, s (NaN: cycle_period_us / 1e6) */
    double mass;              /* kg, of carriage k */
    double curve_v0;          /* m/s */
    double curve_decel;       /* m/s^2 */
    double gap_ahead;         /* m, coupler k-1 */
    double gap_behind;        /* m, coupler k */
    rb_gains gains;           /* theta1/theta2 NaN: the band of PLANT_RunInfo */
    rb_terms terms;
    bool diagnostics;         /* send ECU_Diag_k */
    double idle_timeout;      /* s without any frame during the run before giving up */
    double startup_timeout;   /* s without any frame while starting before giving up */
    double lockstep_neighbour_timeout; /* LOCKSTEP: s after the own sensor frame before
                                        * computing without a missing neighbour (0: wait;
                                        * an in-process harness forces the cycle when idle) */
} rb_params;

/* Defaults: everything the bus announces left to it, gains of ControllerGains. */
void rb_params_default(rb_params *params);

/* Apply `key = value` lines; 0, or -1 with "line N: ..." in `error`. */
int rb_params_parse(rb_params *params, const char *text, char *error, unsigned long error_size);

/* Read and apply a file; 0, or -1 with the reason in `error`. */
int rb_params_load(rb_params *params, const char *path, char *error, unsigned long error_size);

/* Set one key from its text value (the same rules as a file line). */
int rb_params_set(rb_params *params, const char *key, const char *value, char *error,
                  unsigned long error_size);

#endif /* RB_PARAMS_H */
