/* Entry points of librailbrake_ecu.so for hosts that are not C (the tests load it with
 * Python's ctypes): heap-allocated nodes and laws built from configuration text, and
 * plain-type getters, so no caller has to mirror a C struct. The program does not use
 * this file. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "node.h"

rb_node *rb_api_node_create(const char *config_text, int carriage, double now, char *error,
                            size_t error_size);
void rb_api_node_destroy(rb_node *node);
int rb_api_node_state(const rb_node *node);
double rb_api_node_deadline(const rb_node *node);
int rb_api_node_finished(const rb_node *node);
int rb_api_node_exit_code(const rb_node *node);
const char *rb_api_node_reason(const rb_node *node);
unsigned long rb_api_node_cycles(const rb_node *node, int which);
unsigned long rb_api_node_count(const rb_node *node, uint32_t id, int which);
void rb_api_node_last_output(const rb_node *node, double out[6]);
rb_law *rb_api_law_create(const char *config_text, int carriage, char *error,
                          size_t error_size);
rb_e2e_receiver *rb_api_e2e_receiver_create(uint16_t data_id);
void rb_api_e2e_receiver_destroy(rb_e2e_receiver *receiver);
int rb_api_e2e_check(rb_e2e_receiver *receiver, const uint8_t data[8]);
int rb_api_e2e_no_new_data(rb_e2e_receiver *receiver);
int rb_api_e2e_lost(const rb_e2e_receiver *receiver);
int rb_api_e2e_sm_state(const rb_e2e_receiver *receiver);
void rb_api_law_destroy(rb_law *law);
void rb_api_law_step(rb_law *law, double t, double x, double v, const double *vs,
                     const double *xs, int brake_limited, double out[7]);
void rb_api_default_gains(double out[13]);
int rb_api_carriages(void);
const char *rb_api_dbc_sha256(void);

static int params_from(rb_params *params, const char *config_text, int carriage, char *error,
                       size_t error_size)
{
    rb_params_default(params);
    if (config_text != NULL && rb_params_parse(params, config_text, error, error_size) != 0) {
        return -1;
    }
    if (carriage != 0) {
        params->carriage = carriage;
    }
    return 0;
}

rb_node *rb_api_node_create(const char *config_text, int carriage, double now, char *error,
                            size_t error_size)
{
    rb_params params;
    if (params_from(&params, config_text, carriage, error, error_size) != 0) {
        return NULL;
    }
    rb_node *node = malloc(sizeof(*node));
    if (node == NULL) {
        snprintf(error, error_size, "out of memory");
        return NULL;
    }
    if (rb_node_init(node, &params, now, error, error_size) != 0) {
        free(node);
        return NULL;
    }
    return node;
}

void rb_api_node_destroy(rb_node *node)
{
    free(node);
}

int rb_api_node_state(const rb_node *node)
{
    return node->node_state;
}

double rb_api_node_deadline(const rb_node *node)
{
    return node->deadline;
}

int rb_api_node_finished(const rb_node *node)
{
    return node->finished ? 1 : 0;
}

int rb_api_node_exit_code(const rb_node *node)
{
    return node->exit_code;
}

const char *rb_api_node_reason(const rb_node *node)
{
    return node->reason;
}

unsigned long rb_api_node_cycles(const rb_node *node, int which)
{
    switch (which) {
    case 0: return node->cycles_computed;
    case 1: return node->cycles_degraded;
    case 2: return node->cycles_skipped;
    case 3: return node->frames_sent;
    case 4: return node->drops;
    default: return 0;
    }
}

unsigned long rb_api_node_count(const rb_node *node, uint32_t id, int which)
{
    const rb_rx_counters *c = rb_node_counters(node, id);
    if (c == NULL) {
        return 0;
    }
    switch (which) {
    case 0: return c->received;
    case 1: return c->wrong_crc;
    case 2: return c->repeated;
    case 3: return c->wrong_sequence;
    case 4: return c->some_lost;
    case 5: return c->lost;
    case 6: return c->no_new_data;
    case 7: return c->stale;
    case 8: return c->decode_errors;
    case 10: return c->out_of_sequence;
    case 11: return c->sm_invalid;
    case 9: {
        for (int slot = 0; slot < RB_RX_SLOTS; slot++) {
            if (node->rx_id[slot] == id) {
                return (unsigned long)node->rx[slot].sm.state;
            }
        }
        return 0;
    }
    default: return 0;
    }
}

void rb_api_node_last_output(const rb_node *node, double out[6])
{
    out[0] = node->last_output.u;
    out[1] = node->last_output.u1;
    out[2] = node->last_output.u2;
    out[3] = node->last_output.u3;
    out[4] = node->last_output.phi_hat;
    out[5] = node->last_output.v_ref;
}

rb_law *rb_api_law_create(const char *config_text, int carriage, char *error,
                          size_t error_size)
{
    rb_params p;
    if (params_from(&p, config_text, carriage, error, error_size) != 0) {
        return NULL;
    }
    rb_law_setup setup;
    setup.index = p.carriage - 1;
    setup.n = RB_CARRIAGES;
    setup.mass = p.mass;
    setup.dt = isfinite(p.dt) ? p.dt : p.cycle_period_us / 1e6;
    setup.curve_v0 = p.curve_v0;
    setup.curve_decel = p.curve_decel;
    setup.gap_ahead = isfinite(p.gap_ahead) ? p.gap_ahead : 0.0;
    setup.gap_behind = isfinite(p.gap_behind) ? p.gap_behind : 0.0;
    setup.gains = p.gains;
    setup.terms = p.terms;
    if (!isfinite(setup.mass) || !isfinite(setup.curve_v0) || !isfinite(setup.curve_decel) ||
        !isfinite(setup.gains.theta1) || !isfinite(setup.gains.theta2)) {
        snprintf(error, error_size, "mass, curve_v0, curve_decel, theta1, theta2 must be set");
        return NULL;
    }
    rb_law *law = malloc(sizeof(*law));
    if (law == NULL) {
        snprintf(error, error_size, "out of memory");
        return NULL;
    }
    if (rb_law_init(law, &setup, error, error_size) != 0) {
        free(law);
        return NULL;
    }
    return law;
}

void rb_api_law_destroy(rb_law *law)
{
    free(law);
}

void rb_api_law_step(rb_law *law, double t, double x, double v, const double *vs,
                     const double *xs, int brake_limited, double out[7])
{
    rb_law_output o = rb_law_step(law, t, x, v, vs, xs, brake_limited != 0);
    out[0] = o.u;
    out[1] = o.u1;
    out[2] = o.u2;
    out[3] = o.u3;
    out[4] = o.phi_hat;
    out[5] = o.v_ref;
    out[6] = o.barrier_saturated ? 1.0 : 0.0;
}

void rb_api_default_gains(double out[13])
{
    rb_gains g;
    rb_gains_default(&g);
    const double values[13] = { g.alpha1, g.alpha2, g.delta, g.k, g.kd, g.pinning, g.theta1,
                                g.theta2, g.length_unit, g.gamma1, g.gamma2,
                                g.barrier_margin, g.layer_periods };
    memcpy(out, values, sizeof(values));
}

int rb_api_carriages(void)
{
    return RB_CARRIAGES;
}

const char *rb_api_dbc_sha256(void)
{
    return RB_DBC_SHA256;
}

rb_e2e_receiver *rb_api_e2e_receiver_create(uint16_t data_id)
{
    rb_e2e_receiver *receiver = malloc(sizeof(*receiver));
    if (receiver != NULL) {
        rb_e2e_receiver_init(receiver, data_id);
    }
    return receiver;
}

void rb_api_e2e_receiver_destroy(rb_e2e_receiver *receiver)
{
    free(receiver);
}

int rb_api_e2e_check(rb_e2e_receiver *receiver, const uint8_t data[8])
{
    return (int)rb_e2e_check(receiver, data);
}

int rb_api_e2e_no_new_data(rb_e2e_receiver *receiver)
{
    return (int)rb_e2e_no_new_data(receiver);
}

int rb_api_e2e_lost(const rb_e2e_receiver *receiver)
{
    return receiver->lost;
}

int rb_api_e2e_sm_state(const rb_e2e_receiver *receiver)
{
    return (int)receiver->sm.state;
}
