/*
 * Host-side driver for hw/include/tmap.h, used by tests/test_hw_protocol.py.
 *
 *   tmap_pack_cli check        prints the CRC check values of "123456789"
 *   tmap_pack_cli < spec.txt   packs one packet per input line and writes the
 *                              packets, back to back, to stdout (binary)
 *
 * Input line: msg_type flags seq sample_index t_us sample_rate n_samples
 *             n_channels sample_format payload_hex   ("-" for no payload)
 * A line whose header is rejected by tmap_pack() produces no output and a
 * message on stderr; the exit status is then 3.
 *
 * Build: gcc -std=c99 -Wall -Wextra -Werror -O2 -I hw/include hw/test/tmap_pack_cli.c
 */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tmap.h"

static int hexval(int c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

int main(int argc, char **argv) {
  if (argc > 1 && strcmp(argv[1], "check") == 0) {
    const uint8_t s[] = "123456789";
    printf("crc16 %04X\ncrc32 %08" PRIX32 "\n", (unsigned)tmap_crc16_update(0xFFFFu, s, 9),
           tmap_crc32_update(0u, s, 9));
    /* chained update must equal one-shot */
    uint32_t c = tmap_crc32_update(tmap_crc32_update(0u, s, 4), s + 4, 5);
    printf("crc32_chained %08" PRIX32 "\n", c);
    return 0;
  }
  static char line[1 << 22];
  static uint8_t payload[TMAP_MAX_PAYLOAD];
  static uint8_t out[TMAP_PACKET_LEN(TMAP_MAX_PAYLOAD)];
  int status = 0;
  long lineno = 0;
  while (fgets(line, sizeof line, stdin)) {
    lineno++;
    unsigned mt, fl, ns, nch, fmt;
    uint32_t seq, tus, fs;
    uint64_t sidx;
    int off = 0;
    if (sscanf(line, "%u %u %" SCNu32 " %" SCNu64 " %" SCNu32 " %" SCNu32 " %u %u %u %n", &mt, &fl,
               &seq, &sidx, &tus, &fs, &ns, &nch, &fmt, &off) != 9) {
      fprintf(stderr, "line %ld: cannot parse\n", lineno);
      return 2;
    }
    const char *h = line + off;
    size_t n = 0;
    if (*h != '-') {
      while (hexval((unsigned char)h[0]) >= 0 && hexval((unsigned char)h[1]) >= 0) {
        payload[n++] = (uint8_t)(hexval((unsigned char)h[0]) * 16 + hexval((unsigned char)h[1]));
        h += 2;
      }
    }
    tmap_header_t hd;
    hd.msg_type = (uint8_t)mt;
    hd.flags = (uint8_t)fl;
    hd.seq = seq;
    hd.sample_index = sidx;
    hd.t_us = tus;
    hd.sample_rate = fs;
    hd.payload_len = (uint32_t)n;
    hd.n_samples = (uint16_t)ns;
    hd.n_channels = (uint8_t)nch;
    hd.sample_format = (uint8_t)fmt;
    size_t len = tmap_pack(out, sizeof out, &hd, payload);
    if (len == 0) {
      fprintf(stderr, "line %ld: rejected by tmap_pack\n", lineno);
      status = 3;
      continue;
    }
    fwrite(out, 1, len, stdout);
  }
  return status;
}
