/*
 * tmap.h - TMAP v1 packet packing (Teensy Mic-Array Packet), header only.
 *
 * Used by the firmware (hw/firmware/vinejax_teensy) and compiled on the host
 * by tests/test_hw_protocol.py, which checks that vinejax.hw.protocol decodes
 * these bytes and produces the very same bytes itself. The layout is in
 * hw/PROTOCOL.md. Plain C99 (also valid C++), no allocation, no libc beyond
 * memcpy; multi-byte fields are written byte by byte, so the output does not
 * depend on the CPU's endianness.
 */
#ifndef VINEJAX_TMAP_H
#define VINEJAX_TMAP_H

#include <stddef.h>
#include <stdint.h>
#include <string.h>

#ifdef __cplusplus
extern "C" {
#endif

#define TMAP_VERSION 1u
#define TMAP_HEADER_LEN 40u
#define TMAP_CRC_LEN 4u
#define TMAP_MAX_PAYLOAD (1u << 20)
#define TMAP_PACKET_LEN(payload_len) (TMAP_HEADER_LEN + (payload_len) + TMAP_CRC_LEN)

/* msg_type (byte 6) */
#define TMAP_AUDIO 1u
#define TMAP_INFO 2u
#define TMAP_LOG 3u

/* flags (byte 7) */
#define TMAP_FLAG_DISCONT 0x01u      /* device lost samples just before this packet */
#define TMAP_FLAG_STREAM_START 0x02u /* first packet after boot or host open */
#define TMAP_FLAG_CLIP 0x04u         /* a sample in the payload is at full scale */

/* sample_format (byte 35) */
#define TMAP_S16 1u /* int16 LE */
#define TMAP_S24 2u /* 24-bit two's complement, 3 bytes LE */
#define TMAP_S32 3u /* int32 LE, 24-bit data left-justified */
#define TMAP_F32 4u /* IEEE float32 LE */

typedef struct {
  uint8_t msg_type;
  uint8_t flags;
  uint32_t seq;
  uint64_t sample_index;
  uint32_t t_us;
  uint32_t sample_rate;
  uint32_t payload_len;
  uint16_t n_samples;
  uint8_t n_channels;
  uint8_t sample_format;
} tmap_header_t;

static inline uint32_t tmap_bytes_per_sample(uint8_t fmt) {
  switch (fmt) {
    case TMAP_S16: return 2u;
    case TMAP_S24: return 3u;
    case TMAP_S32: return 4u;
    case TMAP_F32: return 4u;
    default: return 0u;
  }
}

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no xorout.
 * check("123456789") == 0x29B1. Pass crc = 0xFFFF to start. */
static inline uint16_t tmap_crc16_update(uint16_t crc, const uint8_t *p, size_t n) {
  while (n--) {
    crc ^= (uint16_t)((uint16_t)(*p++) << 8);
    for (int b = 0; b < 8; b++) {
      crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
  }
  return crc;
}

/* CRC-32/ISO-HDLC (zlib): reflected poly 0xEDB88320, init and xorout 0xFFFFFFFF.
 * check("123456789") == 0xCBF43926. Nibble table: 64 bytes of flash, two
 * lookups per byte (about 1-2 % of a 600 MHz Cortex-M7 at 0.9 MB/s).
 * Start with crc = 0, chain calls, the result is final after each call. */
static inline uint32_t tmap_crc32_update(uint32_t crc, const uint8_t *p, size_t n) {
  static const uint32_t tab[16] = {
      0x00000000u, 0x1DB71064u, 0x3B6E20C8u, 0x26D930ACu, 0x76DC4190u, 0x6B6B51F4u,
      0x4DB26158u, 0x5005713Cu, 0xEDB88320u, 0xF00F9344u, 0xD6D6A3E8u, 0xCB61B38Cu,
      0x9B64C2B0u, 0x86D3D2D4u, 0xA00AE278u, 0xBDBDF21Cu};
  crc = ~crc;
  while (n--) {
    crc ^= *p++;
    crc = (crc >> 4) ^ tab[crc & 15u];
    crc = (crc >> 4) ^ tab[crc & 15u];
  }
  return ~crc;
}

static inline void tmap_put_u16(uint8_t *o, uint16_t v) {
  o[0] = (uint8_t)v;
  o[1] = (uint8_t)(v >> 8);
}

static inline void tmap_put_u32(uint8_t *o, uint32_t v) {
  for (int k = 0; k < 4; k++) o[k] = (uint8_t)(v >> (8 * k));
}

static inline void tmap_put_u64(uint8_t *o, uint64_t v) {
  for (int k = 0; k < 8; k++) o[k] = (uint8_t)(v >> (8 * k));
}

/* Write the 40-byte header (with its CRC-16) to out[0..39]. */
static inline void tmap_write_header(uint8_t *out, const tmap_header_t *h) {
  out[0] = 'T';
  out[1] = 'M';
  out[2] = 'A';
  out[3] = 'P';
  out[4] = (uint8_t)TMAP_VERSION;
  out[5] = (uint8_t)TMAP_HEADER_LEN;
  out[6] = h->msg_type;
  out[7] = h->flags;
  tmap_put_u32(out + 8, h->seq);
  tmap_put_u64(out + 12, h->sample_index);
  tmap_put_u32(out + 20, h->t_us);
  tmap_put_u32(out + 24, h->sample_rate);
  tmap_put_u32(out + 28, h->payload_len);
  tmap_put_u16(out + 32, h->n_samples);
  out[34] = h->n_channels;
  out[35] = h->sample_format;
  tmap_put_u16(out + 36, 0u);
  tmap_put_u16(out + 38, tmap_crc16_update(0xFFFFu, out, 38));
}

/* Check an AUDIO header's size rule; non-AUDIO types only need payload_len <= max. */
static inline int tmap_header_valid(const tmap_header_t *h) {
  if (h->payload_len > TMAP_MAX_PAYLOAD) return 0;
  if (h->msg_type == TMAP_AUDIO) {
    uint32_t bps = tmap_bytes_per_sample(h->sample_format);
    return bps != 0u && h->n_channels >= 1u &&
           h->payload_len == (uint32_t)h->n_samples * h->n_channels * bps;
  }
  return h->msg_type == TMAP_INFO || h->msg_type == TMAP_LOG;
}

/* Pack header + payload + CRC-32 into out (capacity cap bytes).
 * h->payload_len is taken as the payload length. Returns the packet length,
 * or 0 if the header is invalid or the packet does not fit. payload may be
 * NULL when the caller has already placed the payload at out + 40. */
static inline size_t tmap_pack(uint8_t *out, size_t cap, const tmap_header_t *h,
                               const void *payload) {
  if (!tmap_header_valid(h)) return 0;
  size_t total = TMAP_PACKET_LEN((size_t)h->payload_len);
  if (total > cap) return 0;
  tmap_write_header(out, h);
  if (payload != NULL && h->payload_len) memcpy(out + TMAP_HEADER_LEN, payload, h->payload_len);
  tmap_put_u32(out + TMAP_HEADER_LEN + h->payload_len,
               tmap_crc32_update(0u, out, TMAP_HEADER_LEN + h->payload_len));
  return total;
}

#ifdef __cplusplus
}
#endif

#endif /* VINEJAX_TMAP_H */
