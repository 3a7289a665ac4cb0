/* The C ABI in use: `infer WEIGHTS FRAME...` prints the pose of each frame as the CSV of
 * `thermalloc infer` (frame,x,y,z,qw,qx,qy,qz). A frame is a single-channel 8- or 16-bit PNG
 * (read with libpng), or raw pixels given as WIDTHxHEIGHTxBITS:PATH (row-major, host order).
 *
 *   cc -O2 -Iinclude examples/c/infer.c -Ltarget/release -lthermalloc -lpng -o infer
 *   LD_LIBRARY_PATH=target/release ./infer weights-fixtures/tiny.safetensors weights-fixtures/frames/frame_000_8bit.png
 */
#include <png.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "thermalloc.h"

struct frame {
    uint32_t width, height;
    int bits; /* 8 or 16 */
    void *pixels;
};

static int load_png(const char *path, struct frame *f) {
    FILE *file = fopen(path, "rb");
    if (!file) {
        fprintf(stderr, "infer: cannot open %s\n", path);
        return -1;
    }
    png_structp png = png_create_read_struct(PNG_LIBPNG_VER_STRING, NULL, NULL, NULL);
    png_infop info = png ? png_create_info_struct(png) : NULL;
    png_bytep *rows = NULL;
    f->pixels = NULL;
    if (!info || setjmp(png_jmpbuf(png))) {
        fprintf(stderr, "infer: %s is not a readable PNG\n", path);
        png_destroy_read_struct(&png, &info, NULL);
        free(rows);
        free(f->pixels);
        fclose(file);
        return -1;
    }
    png_init_io(png, file);
    png_read_info(png, info);
    int color = png_get_color_type(png, info);
    int depth = png_get_bit_depth(png, info);
    if (color != PNG_COLOR_TYPE_GRAY) {
        fprintf(stderr, "infer: %s is not a single-channel PNG\n", path);
        png_destroy_read_struct(&png, &info, NULL);
        fclose(file);
        return -1;
    }
    if (depth < 8) png_set_expand_gray_1_2_4_to_8(png);
    if (depth == 16) {
        const uint16_t probe = 1;
        if (*(const uint8_t *)&probe == 1) png_set_swap(png); /* PNG is big-endian */
    }
    png_read_update_info(png, info);
    f->width = png_get_image_width(png, info);
    f->height = png_get_image_height(png, info);
    f->bits = depth == 16 ? 16 : 8;
    size_t row_bytes = png_get_rowbytes(png, info);
    f->pixels = malloc(row_bytes * f->height);
    rows = malloc(sizeof(png_bytep) * f->height);
    for (uint32_t y = 0; y < f->height; y++) rows[y] = (png_bytep)f->pixels + y * row_bytes;
    png_read_image(png, rows);
    png_read_end(png, NULL);
    png_destroy_read_struct(&png, &info, NULL);
    free(rows);
    fclose(file);
    return 0;
}

static int load_raw(const char *spec, struct frame *f) {
    char path[4096];
    if (sscanf(spec, "%ux%ux%d:%4095s", &f->width, &f->height, &f->bits, path) != 4 ||
        (f->bits != 8 && f->bits != 16)) {
        fprintf(stderr, "infer: %s: expected WIDTHxHEIGHTxBITS:PATH with BITS 8 or 16\n", spec);
        return -1;
    }
    size_t bytes = (size_t)f->width * f->height * (f->bits / 8);
    FILE *file = fopen(path, "rb");
    f->pixels = malloc(bytes);
    if (!file || fread(f->pixels, 1, bytes, file) != bytes) {
        fprintf(stderr, "infer: cannot read %zu bytes from %s\n", bytes, path);
        if (file) fclose(file);
        free(f->pixels);
        return -1;
    }
    fclose(file);
    return 0;
}

int main(int argc, char **argv) {
    if (argc < 3) {
        fprintf(stderr, "usage: %s WEIGHTS FRAME...\n", argv[0]);
        return 2;
    }
    char *error = NULL;
    /* struct_size first: a library newer than this header reads only the fields it covers. */
    thermalloc_options options = {.struct_size = sizeof(thermalloc_options), .precision = "f32"};
    thermalloc_engine *engine = NULL;
    thermalloc_status created = thermalloc_engine_new(argv[1], &options, &engine, &error);
    if (created != THERMALLOC_OK) {
        fprintf(stderr, "infer: %s (status %d)\n", error, (int)created);
        thermalloc_string_free(error);
        return created == THERMALLOC_NOT_FOUND ? 3 : 1;
    }
    fprintf(stderr, "infer: thermalloc %s\n", thermalloc_version());
    printf("frame,x,y,z,qw,qx,qy,qz\n");
    int status = 0;
    for (int i = 2; i < argc && status == 0; i++) {
        struct frame f;
        int raw = strchr(argv[i], ':') != NULL;
        if ((raw ? load_raw(argv[i], &f) : load_png(argv[i], &f)) != 0) {
            status = 1;
            break;
        }
        float pose[7];
        thermalloc_status rc =
            f.bits == 16
                ? thermalloc_infer_u16(engine, f.pixels, 1, f.height, f.width, pose, &error)
                : thermalloc_infer_u8(engine, f.pixels, 1, f.height, f.width, pose, &error);
        free(f.pixels);
        if (rc != THERMALLOC_OK) {
            fprintf(stderr, "infer: %s: %s\n", argv[i], error);
            thermalloc_string_free(error);
            status = 1;
            break;
        }
        printf("%s", raw ? strchr(argv[i], ':') + 1 : argv[i]);
        for (int k = 0; k < 7; k++) printf(",%.9g", pose[k]);
        printf("\n");
    }
    thermalloc_engine_free(engine);
    return status;
}
