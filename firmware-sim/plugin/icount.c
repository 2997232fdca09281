/*
 * Counts the guest instructions QEMU executes: a TCG plugin (API version 1, QEMU 7.2+).
 *
 *   -plugin libo3n-icount.so,outfile=PATH[,begin=ADDR,end=ADDR]
 *
 * Every translated block adds its instruction count to one counter when it starts executing
 * (an inline add, no callback per instruction), so a block left early by an exception counts
 * in full: an overcount of a few instructions per exception, and the firmware takes none on
 * its way. `begin` and `end` are the entry addresses of two marker functions; the counter is
 * read each time one of them is entered (a marker's entry starts a block, since the call that
 * reaches it ends one, so the reading is exact to the block). At exit PATH receives
 *
 *   total=N
 *   begin=N      (the counter when `begin` was last entered; absent if never)
 *   end=N
 */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "qemu-plugin-v1.h"

QEMU_PLUGIN_EXPORT int qemu_plugin_version = QEMU_PLUGIN_VERSION;

static uint64_t insns;
static uint64_t begin_pc = UINT64_MAX, end_pc = UINT64_MAX;
static uint64_t at_begin, at_end;
static int seen_begin, seen_end;
static char outfile[4096];

static void on_begin(unsigned int vcpu, void *userdata)
{
    (void)vcpu;
    (void)userdata;
    at_begin = insns;
    seen_begin = 1;
}

static void on_end(unsigned int vcpu, void *userdata)
{
    (void)vcpu;
    (void)userdata;
    at_end = insns;
    seen_end = 1;
}

static void on_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    (void)id;
    size_t n = qemu_plugin_tb_n_insns(tb);
    qemu_plugin_register_vcpu_tb_exec_inline(tb, QEMU_PLUGIN_INLINE_ADD_U64, &insns, n);
    for (size_t i = 0; i < n; i++) {
        struct qemu_plugin_insn *insn = qemu_plugin_tb_get_insn(tb, i);
        uint64_t pc = qemu_plugin_insn_vaddr(insn);
        if (pc == begin_pc) {
            qemu_plugin_register_vcpu_insn_exec_cb(insn, on_begin, QEMU_PLUGIN_CB_NO_REGS, NULL);
        } else if (pc == end_pc) {
            qemu_plugin_register_vcpu_insn_exec_cb(insn, on_end, QEMU_PLUGIN_CB_NO_REGS, NULL);
        }
    }
}

static void write_counts(qemu_plugin_id_t id, void *userdata)
{
    (void)id;
    (void)userdata;
    FILE *f = fopen(outfile, "w");
    if (f == NULL) {
        perror(outfile);
        return;
    }
    fprintf(f, "total=%" PRIu64 "\n", insns);
    if (seen_begin) {
        fprintf(f, "begin=%" PRIu64 "\n", at_begin);
    }
    if (seen_end) {
        fprintf(f, "end=%" PRIu64 "\n", at_end);
    }
    fclose(f);
}

static int parse_addr(const char *s, uint64_t *out)
{
    char *end = NULL;
    unsigned long long v = strtoull(s, &end, 0);
    if (end == s || *end != '\0') {
        return -1;
    }
    *out = (uint64_t)v;
    return 0;
}

QEMU_PLUGIN_EXPORT int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info,
                                           int argc, char **argv)
{
    (void)info;
    for (int i = 0; i < argc; i++) {
        const char *a = argv[i];
        if (strncmp(a, "outfile=", 8) == 0 && strlen(a + 8) < sizeof outfile) {
            strcpy(outfile, a + 8);
        } else if (strncmp(a, "begin=", 6) == 0 && parse_addr(a + 6, &begin_pc) == 0) {
        } else if (strncmp(a, "end=", 4) == 0 && parse_addr(a + 4, &end_pc) == 0) {
        } else {
            fprintf(stderr, "o3n-icount: bad argument '%s'\n", a);
            return -1;
        }
    }
    if (outfile[0] == '\0') {
        fprintf(stderr, "o3n-icount: outfile=PATH is required\n");
        return -1;
    }
    qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate);
    qemu_plugin_register_atexit_cb(id, write_counts, NULL);
    return 0;
}
