/* railbrake-ecu: the reference brake ECU of one carriage on a Linux SocketCAN interface.
 *
 *   railbrake-ecu K [--bus IFACE] [--config FILE] [--set KEY=VALUE]... [--no-diag]
 *                   [--idle-timeout S] [--startup-timeout S] [--stats FILE] [--quiet]
 *
 * The node (node.c) does the protocol; this file is the SocketCAN driver: one CAN_RAW
 * socket with kernel filters for the frames the ECU reads, a ppoll() loop on
 * CLOCK_MONOTONIC, and the exit code of docs/interface.md (0 stopped, 3 the plant
 * aborted, 1 fault or silent plant, 2 usage or bus error).
 */
#define _GNU_SOURCE

#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <net/if.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <linux/can.h>
#include <linux/can/raw.h>

#include "node.h"
#include "train.h"

#define EXIT_USAGE 2
#define SEND_RETRY_S 1.0

static double monotonic(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static void usage(FILE *out)
{
    fprintf(out,
            "usage: railbrake-ecu K [--bus IFACE] [--config FILE] [--set KEY=VALUE]...\n"
            "                     [--no-diag] [--idle-timeout S] [--startup-timeout S]\n"
            "                     [--stats FILE] [--quiet] [--version]\n"
            "The brake ECU of carriage K (1..%d) on SocketCAN interface IFACE (default vcan0;\n"
            "'socketcan:' in front is accepted). Parameters not set by --config/--set come\n"
            "from the plant's PLANT_RunInfo; see src/ecu/c/README.md.\n",
            RB_CARRIAGES);
}

static int open_socket(const char *ifname, const rb_node *node, char *error, size_t size)
{
    int fd = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (fd < 0) {
        snprintf(error, size, "%s: socket(PF_CAN): %s (no SocketCAN in this kernel?)", ifname,
                 strerror(errno));
        return -1;
    }
    unsigned index = if_nametoindex(ifname);
    if (index == 0) {
        snprintf(error, size, "no CAN interface %s: %s", ifname, strerror(errno));
        close(fd);
        return -1;
    }
    struct can_filter filters[RB_RX_SLOTS];
    int count = 0;
    for (int slot = 0; slot < RB_RX_SLOTS; slot++) {
        if (node->rx_id[slot] != 0u) {
            filters[count].can_id = node->rx_id[slot];
            /* standard data frames of exactly this ID: no extended, no remote frames */
            filters[count].can_mask = CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG;
            count++;
        }
    }
    if (setsockopt(fd, SOL_CAN_RAW, CAN_RAW_FILTER, filters,
                   (socklen_t)(sizeof(filters[0]) * (size_t)count)) != 0) {
        snprintf(error, size, "CAN_RAW_FILTER: %s", strerror(errno));
        close(fd);
        return -1;
    }
    struct sockaddr_can address;
    memset(&address, 0, sizeof(address));
    address.can_family = AF_CAN;
    address.can_ifindex = (int)index;
    if (bind(fd, (struct sockaddr *)&address, sizeof(address)) != 0) {
        snprintf(error, size, "bind(%s): %s", ifname, strerror(errno));
        close(fd);
        return -1;
    }
    if (fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK) != 0) {
        snprintf(error, size, "O_NONBLOCK: %s", strerror(errno));
        close(fd);
        return -1;
    }
    return fd;
}

/* Send every frame the node queued, in order; a full queue is waited out for a while. */
static int flush(int fd, rb_node *node, char *error, size_t size)
{
    rb_frame frame;
    while (rb_node_pop(node, &frame)) {
        struct can_frame out;
        memset(&out, 0, sizeof(out));
        out.can_id = frame.id;
        out.can_dlc = frame.len;
        memcpy(out.data, frame.data, frame.len);
        double give_up = monotonic() + SEND_RETRY_S;
        for (;;) {
            ssize_t written = write(fd, &out, sizeof(out));
            if (written == (ssize_t)sizeof(out)) {
                break;
            }
            if (written < 0 && (errno == ENOBUFS || errno == EAGAIN || errno == EINTR) &&
                monotonic() < give_up) {
                struct timespec pause = { 0, 100000 };
                nanosleep(&pause, NULL);
                continue;
            }
            snprintf(error, size, "write(0x%03x): %s", (unsigned)frame.id,
                     written < 0 ? strerror(errno) : "short write");
            return -1;
        }
    }
    return 0;
}

static void write_counters(FILE *f, const rb_node *node, const char *name, size_t offset)
{
    fprintf(f, "  \"%s\": {", name);
    bool first = true;
    for (int slot = 0; slot < RB_RX_SLOTS; slot++) {
        if (node->rx_id[slot] == 0u) {
            continue;
        }
        unsigned long value;
        memcpy(&value, (const char *)&node->counters[slot] + offset, sizeof(value));
        if (value != 0) {
            fprintf(f, "%s\"0x%03x\": %lu", first ? "" : ", ", (unsigned)node->rx_id[slot],
                    value);
            first = false;
        }
    }
    fprintf(f, "},\n");
}

static void json_string(FILE *f, const char *text)
{
    fputc('"', f);
    for (const char *c = text; *c; c++) {
        if (*c == '"' || *c == '\\') {
            fputc('\\', f);
        }
        if ((unsigned char)*c >= 0x20) {
            fputc(*c, f);
        }
    }
    fputc('"', f);
}

static void write_stats(const char *path, const rb_node *node)
{
    FILE *f = fopen(path, "w");
    if (f == NULL) {
        fprintf(stderr, "railbrake-ecu %d: cannot write %s: %s\n", node->k, path,
                strerror(errno));
        return;
    }
    fprintf(f, "{\n  \"carriage\": %d,\n  \"exit_code\": %d,\n  \"reason\": ", node->k,
            node->exit_code);
    json_string(f, node->reason);
    fprintf(f, ",\n  \"node_state\": %d,\n  \"dbc_sha256\": \"%s\",\n", node->node_state,
            RB_DBC_SHA256);
    fprintf(f, "  \"cycles_computed\": %lu,\n  \"cycles_degraded\": %lu,\n"
            "  \"cycles_skipped\": %lu,\n  \"neighbour_drops\": %lu,\n"
            "  \"frames_sent\": %lu,\n  \"unknown_frames\": %lu,\n",
            node->cycles_computed, node->cycles_degraded, node->cycles_skipped, node->drops,
            node->frames_sent, node->unknown_frames);
    write_counters(f, node, "received", offsetof(rb_rx_counters, received));
    write_counters(f, node, "wrong_crc", offsetof(rb_rx_counters, wrong_crc));
    write_counters(f, node, "repeated", offsetof(rb_rx_counters, repeated));
    write_counters(f, node, "wrong_sequence", offsetof(rb_rx_counters, wrong_sequence));
    write_counters(f, node, "some_lost", offsetof(rb_rx_counters, some_lost));
    write_counters(f, node, "lost", offsetof(rb_rx_counters, lost));
    write_counters(f, node, "no_new_data", offsetof(rb_rx_counters, no_new_data));
    write_counters(f, node, "stale", offsetof(rb_rx_counters, stale));
    write_counters(f, node, "decode_errors", offsetof(rb_rx_counters, decode_errors));
    write_counters(f, node, "out_of_sequence", offsetof(rb_rx_counters, out_of_sequence));
    write_counters(f, node, "sm_invalid", offsetof(rb_rx_counters, sm_invalid));
    fprintf(f, "  \"e2e_sm\": {");
    bool first = true;
    for (int slot = 0; slot < RB_RX_SLOTS; slot++) {
        if (node->rx_id[slot] != 0u) {
            fprintf(f, "%s\"0x%03x\": \"%s\"", first ? "" : ", ", (unsigned)node->rx_id[slot],
                    rb_e2e_sm_state_name(node->rx[slot].sm.state));
            first = false;
        }
    }
    fprintf(f, "}\n}\n");
    fclose(f);
}

static unsigned long total(const rb_node *node, size_t offset)
{
    unsigned long sum = 0;
    for (int slot = 0; slot < RB_RX_SLOTS; slot++) {
        unsigned long value;
        memcpy(&value, (const char *)&node->counters[slot] + offset, sizeof(value));
        sum += value;
    }
    return sum;
}

static int number(const char *text, double *out)
{
    char *end = NULL;
    double value = strtod(text, &end);
    if (end == text || *end != '\0' || !(value > 0.0) || !isfinite(value)) {
        return -1;
    }
    *out = value;
    return 0;
}

int main(int argc, char **argv)
{
    rb_params params;
    rb_params_default(&params);
    const char *ifname = "vcan0";
    const char *stats = NULL;
    bool quiet = false;
    char error[512];
    int k = 0;
    for (int i = 1; i < argc; i++) {
        const char *arg = argv[i];
        const char *value = i + 1 < argc ? argv[i + 1] : NULL;
        if (strcmp(arg, "-h") == 0 || strcmp(arg, "--help") == 0) {
            usage(stdout);
            return 0;
        } else if (strcmp(arg, "--version") == 0) {
            printf("railbrake-ecu protocol %u, %d carriages, DBC sha256 %s\n",
                   RB_PROTOCOL_VERSION, RB_CARRIAGES, RB_DBC_SHA256);
            return 0;
        } else if (strcmp(arg, "--no-diag") == 0) {
            params.diagnostics = false;
        } else if (strcmp(arg, "--quiet") == 0) {
            quiet = true;
        } else if (value != NULL && strcmp(arg, "--bus") == 0) {
            ifname = strncmp(value, "socketcan:", 10) == 0 ? value + 10 : value;
            i++;
        } else if (value != NULL && strcmp(arg, "--config") == 0) {
            if (rb_params_load(&params, value, error, sizeof(error)) != 0) {
                fprintf(stderr, "railbrake-ecu: --config %s\n", error);
                return EXIT_USAGE;
            }
            i++;
        } else if (value != NULL && strcmp(arg, "--set") == 0) {
            if (rb_params_parse(&params, value, error, sizeof(error)) != 0) {
                fprintf(stderr, "railbrake-ecu: --set %s: %s\n", value, error);
                return EXIT_USAGE;
            }
            i++;
        } else if (value != NULL && strcmp(arg, "--idle-timeout") == 0) {
            if (number(value, &params.idle_timeout) != 0) {
                fprintf(stderr, "railbrake-ecu: --idle-timeout %s: not a positive number\n",
                        value);
                return EXIT_USAGE;
            }
            i++;
        } else if (value != NULL && strcmp(arg, "--startup-timeout") == 0) {
            if (number(value, &params.startup_timeout) != 0) {
                fprintf(stderr, "railbrake-ecu: --startup-timeout %s: not a positive number\n",
                        value);
                return EXIT_USAGE;
            }
            i++;
        } else if (value != NULL && strcmp(arg, "--stats") == 0) {
            stats = value;
            i++;
        } else if (arg[0] != '-' && k == 0) {
            char *end = NULL;
            long parsed = strtol(arg, &end, 10);
            if (end == arg || *end != '\0' || parsed < 1 || parsed > RB_CARRIAGES) {
                fprintf(stderr, "railbrake-ecu: carriage %s: expected 1..%d\n", arg,
                        RB_CARRIAGES);
                return EXIT_USAGE;
            }
            k = (int)parsed;
        } else {
            fprintf(stderr, "railbrake-ecu: unexpected argument %s\n", arg);
            usage(stderr);
            return EXIT_USAGE;
        }
    }
    if (k == 0 && params.carriage == 0) {
        usage(stderr);
        return EXIT_USAGE;
    }
    if (k != 0 && params.carriage != 0 && k != params.carriage) {
        fprintf(stderr, "railbrake-ecu: carriage %d, but the configuration is for %d\n", k,
                params.carriage);
        return EXIT_USAGE;
    }
    if (k != 0) {
        params.carriage = k;
    }

    static rb_node node; /* large: keep it off the stack */
    if (rb_node_init(&node, &params, monotonic(), error, sizeof(error)) != 0) {
        fprintf(stderr, "railbrake-ecu: %s\n", error);
        return EXIT_USAGE;
    }
    int fd = open_socket(ifname, &node, error, sizeof(error));
    if (fd < 0) {
        fprintf(stderr, "railbrake-ecu %d: %s\n", node.k, error);
        return EXIT_USAGE;
    }
    int code = 0;
    char io_error[160];
    while (!node.finished) {
        double wake = rb_node_tick(&node, monotonic());
        if (flush(fd, &node, io_error, sizeof(io_error)) != 0) {
            snprintf(node.reason, sizeof(node.reason), "ECU%d: %s", node.k, io_error);
            node.exit_code = 1;
            break;
        }
        if (node.finished) {
            break;
        }
        double wait = wake - monotonic();
        if (wait < 0.0) {
            wait = 0.0;
        }
        if (wait > 1.0) {
            wait = 1.0;
        }
        struct timespec timeout = { (time_t)wait, (long)((wait - floor(wait)) * 1e9) };
        struct pollfd pfd = { fd, POLLIN, 0 };
        int ready = ppoll(&pfd, 1, &timeout, NULL);
        if (ready < 0 && errno != EINTR) {
            snprintf(node.reason, sizeof(node.reason), "ECU%d: poll: %s", node.k,
                     strerror(errno));
            node.exit_code = 1;
            break;
        }
        if (ready <= 0) {
            continue;
        }
        for (;;) {
            struct can_frame in;
            ssize_t got = read(fd, &in, sizeof(in));
            if (got < 0) {
                if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) {
                    break;
                }
                snprintf(node.reason, sizeof(node.reason), "ECU%d: read: %s", node.k,
                         strerror(errno));
                node.exit_code = 1;
                node.finished = true;
                break;
            }
            if (got != (ssize_t)sizeof(in) || (in.can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG |
                                                            CAN_ERR_FLAG))) {
                continue;
            }
            rb_node_receive(&node, in.can_id & CAN_SFF_MASK, in.data, in.can_dlc,
                            monotonic());
            if (flush(fd, &node, io_error, sizeof(io_error)) != 0) {
                snprintf(node.reason, sizeof(node.reason), "ECU%d: %s", node.k, io_error);
                node.exit_code = 1;
                node.finished = true;
                break;
            }
            if (node.finished) {
                break;
            }
        }
    }
    code = node.exit_code;
    close(fd);
    if (stats != NULL) {
        write_stats(stats, &node);
    }
    if (!quiet || code != 0) {
        fprintf(stderr,
                "railbrake-ecu %d: %s; %lu cycles (%lu degraded, %lu skipped, "
                "%lu neighbour drops); "
                "dropped: %lu wrong CRC, %lu repeated, %lu stale, %lu undecodable; "
                "%lu lost\n",
                node.k, node.reason[0] ? node.reason : "stopped", node.cycles_computed,
                node.cycles_degraded, node.cycles_skipped, node.drops,
                total(&node, offsetof(rb_rx_counters, wrong_crc)),
                total(&node, offsetof(rb_rx_counters, repeated)),
                total(&node, offsetof(rb_rx_counters, stale)),
                total(&node, offsetof(rb_rx_counters, decode_errors)),
                total(&node, offsetof(rb_rx_counters, lost)));
    }
    return code;
}
