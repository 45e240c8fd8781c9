#include "params.h"

#include <ctype.h>
#include <errno.h>
#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "train_layout.h"

enum kind { KIND_DOUBLE, KIND_INT, KIND_BOOL };

struct key {
    const char *name;
    enum kind kind;
    size_t offset;
};

#define GAIN(field) { #field, KIND_DOUBLE, offsetof(rb_params, gains) + offsetof(rb_gains, field) }
#define TERM(field) { #field, KIND_BOOL, offsetof(rb_params, terms) + offsetof(rb_terms, field) }

static const struct key KEYS[] = {
    { "carriage", KIND_INT, offsetof(rb_params, carriage) },
    { "cycle_period_us", KIND_INT, offsetof(rb_params, cycle_period_us) },
    { "dt", KIND_DOUBLE, offsetof(rb_params, dt) },
    { "mass", KIND_DOUBLE, offsetof(rb_params, mass) },
    { "curve_v0", KIND_DOUBLE, offsetof(rb_params, curve_v0) },
    { "curve_decel", KIND_DOUBLE, offsetof(rb_params, curve_decel) },
    { "gap_ahead", KIND_DOUBLE, offsetof(rb_params, gap_ahead) },
    { "gap_behind", KIND_DOUBLE, offsetof(rb_params, gap_behind) },
    GAIN(alpha1), GAIN(alpha2), GAIN(delta), GAIN(k), GAIN(kd), GAIN(pinning),
    GAIN(theta1), GAIN(theta2), GAIN(length_unit), GAIN(gamma1), GAIN(gamma2),
    GAIN(barrier_margin), GAIN(layer_periods),
    TERM(consensus), TERM(potential), TERM(tracking), TERM(compensation),
    { "diagnostics", KIND_BOOL, offsetof(rb_params, diagnostics) },
    { "idle_timeout", KIND_DOUBLE, offsetof(rb_params, idle_timeout) },
    { "startup_timeout", KIND_DOUBLE, offsetof(rb_params, startup_timeout) },
    { "lockstep_neighbour_timeout", KIND_DOUBLE,
      offsetof(rb_params, lockstep_neighbour_timeout) },
};

void rb_params_default(rb_params *p)
{
    memset(p, 0, sizeof(*p));
    p->carriage = 0;
    p->cycle_period_us = (int)(RB_CYCLE_MS * 1000u);
    p->dt = NAN;
    p->mass = NAN;
    p->curve_v0 = NAN;
    p->curve_decel = NAN;
    p->gap_ahead = NAN;
    p->gap_behind = NAN;
    rb_gains_default(&p->gains);
    p->gains.theta1 = NAN;
    p->gains.theta2 = NAN;
    rb_terms_default(&p->terms);
    p->diagnostics = true;
    p->idle_timeout = 30.0;
    p->startup_timeout = 120.0;
    p->lockstep_neighbour_timeout = 1.0; /* as `hil ecu` (EcuNode.LOCKSTEP_NEIGHBOUR_TIMEOUT_S) */
}

int rb_params_set(rb_params *p, const char *key, const char *value, char *error,
                  unsigned long error_size)
{
    const struct key *found = NULL;
    for (size_t i = 0; i < sizeof(KEYS) / sizeof(KEYS[0]); i++) {
        if (strcmp(KEYS[i].name, key) == 0) {
            found = &KEYS[i];
        }
    }
    if (found == NULL) {
        snprintf(error, error_size, "unknown key '%s'", key);
        return -1;
    }
    char *field = (char *)p + found->offset;
    char *end = NULL;
    errno = 0;
    switch (found->kind) {
    case KIND_DOUBLE: {
        double d = strtod(value, &end);
        if (end == value || *end != '\0' || errno == ERANGE || !isfinite(d)) {
            snprintf(error, error_size, "%s: '%s' is not a finite number", key, value);
            return -1;
        }
        memcpy(field, &d, sizeof(d));
        return 0;
    }
    case KIND_INT: {
        long l = strtol(value, &end, 10);
        if (end == value || *end != '\0' || errno == ERANGE || l < 0 || l > 1000000000L) {
            snprintf(error, error_size, "%s: '%s' is not a non-negative integer", key, value);
            return -1;
        }
        int i = (int)l;
        memcpy(field, &i, sizeof(i));
        return 0;
    }
    case KIND_BOOL: {
        bool b;
        if (strcmp(value, "true") == 0 || strcmp(value, "1") == 0) {
            b = true;
        } else if (strcmp(value, "false") == 0 || strcmp(value, "0") == 0) {
            b = false;
        } else {
            snprintf(error, error_size, "%s: '%s' is not true/false/1/0", key, value);
            return -1;
        }
        memcpy(field, &b, sizeof(b));
        return 0;
    }
    }
    return -1;
}

static char *trim(char *s)
{
    while (isspace((unsigned char)*s)) {
        s++;
    }
    char *end = s + strlen(s);
    while (end > s && isspace((unsigned char)end[-1])) {
        *--end = '\0';
    }
    return s;
}

int rb_params_parse(rb_params *p, const char *text, char *error, unsigned long error_size)
{
    char line[512];
    int number = 0;
    const char *cursor = text;
    while (*cursor != '\0') {
        const char *newline = strchr(cursor, '\n');
        size_t length = newline ? (size_t)(newline - cursor) : strlen(cursor);
        number++;
        if (length >= sizeof(line)) {
            snprintf(error, error_size, "line %d: longer than %zu characters", number,
                     sizeof(line) - 1);
            return -1;
        }
        memcpy(line, cursor, length);
        line[length] = '\0';
        cursor += length + (newline ? 1 : 0);
        char *hash = strchr(line, '#');
        if (hash != NULL) {
            *hash = '\0';
        }
        char *content = trim(line);
        if (*content == '\0') {
            continue;
        }
        char *equals = strchr(content, '=');
        if (equals == NULL) {
            snprintf(error, error_size, "line %d: expected 'key = value'", number);
            return -1;
        }
        *equals = '\0';
        char reason[256];
        if (rb_params_set(p, trim(content), trim(equals + 1), reason, sizeof(reason)) != 0) {
            snprintf(error, error_size, "line %d: %s", number, reason);
            return -1;
        }
    }
    return 0;
}

int rb_params_load(rb_params *p, const char *path, char *error, unsigned long error_size)
{
    FILE *file = fopen(path, "r");
    if (file == NULL) {
        snprintf(error, error_size, "%s: %s", path, strerror(errno));
        return -1;
    }
    enum { LIMIT = 65536 };
    char *text = malloc(LIMIT);
    if (text == NULL) {
        fclose(file);
        snprintf(error, error_size, "%s: out of memory", path);
        return -1;
    }
    size_t length = fread(text, 1, LIMIT - 1, file);
    int failed = ferror(file);
    fclose(file);
    if (failed || length == LIMIT - 1) {
        snprintf(error, error_size, "%s: cannot read it (or it exceeds %d bytes)", path,
                 LIMIT - 2);
        free(text);
        return -1;
    }
    text[length] = '\0';
    char reason[384];
    int result = rb_params_parse(p, text, reason, sizeof(reason));
    free(text);
    if (result != 0) {
        snprintf(error, error_size, "%s: %s", path, reason);
        return -1;
    }
    return 0;
}
