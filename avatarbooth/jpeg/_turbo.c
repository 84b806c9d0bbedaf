/* Cropped and DCT-scaled JPEG decoding with the system's libjpeg-turbo (IJG + BSD-3-Clause).
 *
 * Two functions, wrapped by avatarbooth/jpeg/__init__.py (which documents them):
 *
 *   header(data) -> (width, height, components)        as stored, before any EXIF orientation
 *   decode(data, x, y, w, h, scale_denom, gray, out) -> (buffer, height, width, channels)
 *
 * decode() returns the rows y .. y+h-1 and columns x .. x+w-1 of the image scaled by
 * 1/scale_denom in the DCT domain (1, 2, 4 or 8), in BGR (3 channels) or grey (1). Only the
 * region is made: jpeg_skip_scanlines passes the rows above it without the inverse DCT,
 * colour conversion or upsampling, jpeg_crop_scanline limits the decoded columns to the
 * region's iMCU columns, and decoding stops after its last row. The entropy-coded data up to
 * that row is still read (a baseline JPEG has no index into it).
 *
 * libjpeg reports errors through error_exit, which must not return: ours longjmps back to the
 * phase that was running, which destroys the decompressor and raises ValueError with
 * libjpeg's message. Warnings (corrupt data that libjpeg would paper over, e.g. a truncated
 * file padded with grey) are treated as errors too. The decoding runs without the GIL.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <setjmp.h>
#include <stdio.h>
#include <string.h>

#include <jpeglib.h>

#define STRINGIFY2(v) #v
#define STRINGIFY(v) STRINGIFY2(v)

typedef struct {
    struct jpeg_error_mgr pub;
    jmp_buf jump;
    char message[JMSG_LENGTH_MAX];
} ErrorManager;

static void error_exit(j_common_ptr cinfo) {
    ErrorManager *err = (ErrorManager *)cinfo->err;
    (*cinfo->err->format_message)(cinfo, err->message);
    longjmp(err->jump, 1);
}

static void emit_message(j_common_ptr cinfo, int msg_level) {
    if (msg_level < 0) { /* a warning: corrupt data libjpeg would decode anyway */
        error_exit(cinfo);
    }
}

typedef struct {
    struct jpeg_decompress_struct cinfo;
    ErrorManager err;
    int created;
    /* the request, in output (scaled) pixels */
    unsigned int x, y, w, h;
    /* after start(): the crop libjpeg decodes (x0 <= x, iMCU-aligned) and its width */
    JDIMENSION crop_x, crop_w;
    int channels;
} Decoder;

/* Phase 1, without the GIL: header, output format and scale, start, column crop.
 * Returns 0, or -1 with err.message set. */
static int start(Decoder *d, const unsigned char *data, size_t size, int scale_denom, int gray,
                 long x, long y, long w, long h) {
    if (setjmp(d->err.jump)) {
        return -1;
    }
    jpeg_create_decompress(&d->cinfo);
    d->created = 1;
    jpeg_mem_src(&d->cinfo, data, (unsigned long)size);
    jpeg_read_header(&d->cinfo, TRUE);
    d->cinfo.out_color_space = gray ? JCS_GRAYSCALE : JCS_EXT_BGR;
    d->cinfo.scale_num = 1;
    d->cinfo.scale_denom = (unsigned int)scale_denom;
    d->cinfo.dct_method = JDCT_ISLOW;       /* libjpeg's default, as cv2.imdecode and simplejpeg */
    d->cinfo.do_fancy_upsampling = TRUE;
    jpeg_start_decompress(&d->cinfo);
    d->channels = d->cinfo.output_components;
    long W = (long)d->cinfo.output_width, H = (long)d->cinfo.output_height;
    if (w < 0) w = W - x;
    if (h < 0) h = H - y;
    if (x < 0 || y < 0 || w <= 0 || h <= 0 || x + w > W || y + h > H) {
        snprintf(d->err.message, sizeof d->err.message,
                 "region x=%ld y=%ld w=%ld h=%ld is not inside the %ldx%ld image", x, y, w, h, W, H);
        return -1;
    }
    d->x = (unsigned int)x; d->y = (unsigned int)y; d->w = (unsigned int)w; d->h = (unsigned int)h;
    /* The crop's first and last columns are image edges to libjpeg's fancy upsampler, which
     * computes them from one chroma sample instead of two: one iMCU more on each side keeps
     * the region's pixels those of the whole image's decode. */
    long margin = (long)d->cinfo.max_h_samp_factor * d->cinfo.min_DCT_scaled_size;
    long cx0 = x - margin > 0 ? x - margin : 0, cx1 = x + w + margin < W ? x + w + margin : W;
    d->crop_x = (JDIMENSION)cx0;
    d->crop_w = (JDIMENSION)(cx1 - cx0);
    if (d->crop_w < d->cinfo.output_width) {
        jpeg_crop_scanline(&d->cinfo, &d->crop_x, &d->crop_w);  /* widens to iMCU boundaries */
    }
    return 0;
}

/* Rows per jpeg_read_scanlines call: several at once let libjpeg upsample straight into them
 * (one at a time, h2v2 fancy upsampling goes through a spare row and costs ~1.5x the time). */
#define BATCH_ROWS 16

/* Phase 2, without the GIL: the region's rows into out (h rows of w * channels bytes); rows is
 * a buffer of BATCH_ROWS decoded rows (crop_w * channels bytes each), or NULL when the crop is
 * the region (then libjpeg writes into out directly). */
static int read_region(Decoder *d, unsigned char *out, unsigned char *rows) {
    if (setjmp(d->err.jump)) {
        return -1;
    }
    if (d->y > 0 && jpeg_skip_scanlines(&d->cinfo, d->y) != d->y) {
        snprintf(d->err.message, sizeof d->err.message, "could not skip to row %u", d->y);
        return -1;
    }
    size_t skip = (size_t)(d->x - d->crop_x) * d->channels, n = (size_t)d->w * d->channels;
    size_t stride = (size_t)d->crop_w * d->channels;
    JSAMPROW pointers[BATCH_ROWS];
    unsigned int r = 0;
    while (r < d->h) {
        unsigned int want = d->h - r < BATCH_ROWS ? d->h - r : BATCH_ROWS;
        for (unsigned int k = 0; k < want; k++) {
            pointers[k] = rows != NULL ? rows + k * stride : out + (size_t)(r + k) * n;
        }
        JDIMENSION got = jpeg_read_scanlines(&d->cinfo, pointers, want);
        if (got == 0) {
            snprintf(d->err.message, sizeof d->err.message, "the image data ends at row %u", d->y + r);
            return -1;
        }
        if (rows != NULL) {
            for (unsigned int k = 0; k < got; k++) {
                memcpy(out + (size_t)(r + k) * n, rows + k * stride + skip, n);
            }
        }
        r += got;
    }
    if (d->cinfo.output_scanline < d->cinfo.output_height) {
        jpeg_abort_decompress(&d->cinfo);   /* the rows below the region are not needed */
    } else {
        jpeg_finish_decompress(&d->cinfo);
    }
    return 0;
}

static void init_decoder(Decoder *d) {
    memset(d, 0, sizeof *d);
    d->cinfo.err = jpeg_std_error(&d->err.pub);
    d->err.pub.error_exit = error_exit;
    d->err.pub.emit_message = emit_message;
}

static PyObject *fail(Decoder *d) {
    PyErr_Format(PyExc_ValueError, "libjpeg: %s", d->err.message);
    return NULL;
}

static PyObject *py_header(PyObject *self, PyObject *args) {
    Py_buffer buf;
    if (!PyArg_ParseTuple(args, "y*", &buf)) {
        return NULL;
    }
    Decoder d;
    init_decoder(&d);
    int ok;
    Py_BEGIN_ALLOW_THREADS
    ok = 0;
    if (setjmp(d.err.jump)) {
        ok = -1;
    } else {
        jpeg_create_decompress(&d.cinfo);
        d.created = 1;
        jpeg_mem_src(&d.cinfo, (const unsigned char *)buf.buf, (unsigned long)buf.len);
        jpeg_read_header(&d.cinfo, TRUE);
    }
    Py_END_ALLOW_THREADS
    PyObject *result = NULL;
    if (ok == 0) {
        result = Py_BuildValue("(III)", (unsigned int)d.cinfo.image_width, (unsigned int)d.cinfo.image_height,
                               (unsigned int)d.cinfo.num_components);
    } else {
        fail(&d);
    }
    if (d.created) {
        jpeg_destroy_decompress(&d.cinfo);
    }
    PyBuffer_Release(&buf);
    return result;
}

static PyObject *py_decode(PyObject *self, PyObject *args) {
    Py_buffer buf, outbuf = {0};
    long x, y, w, h;
    int scale_denom, gray;
    PyObject *out_obj;
    if (!PyArg_ParseTuple(args, "y*lllliiO", &buf, &x, &y, &w, &h, &scale_denom, &gray, &out_obj)) {
        return NULL;
    }
    if (scale_denom != 1 && scale_denom != 2 && scale_denom != 4 && scale_denom != 8) {
        PyBuffer_Release(&buf);
        return PyErr_Format(PyExc_ValueError, "scale_denom must be 1, 2, 4 or 8, not %d", scale_denom);
    }
    Decoder *d = PyMem_RawMalloc(sizeof(Decoder));
    if (d == NULL) {
        PyBuffer_Release(&buf);
        return PyErr_NoMemory();
    }
    init_decoder(d);
    PyObject *result = NULL, *target = NULL;
    unsigned char *row = NULL;
    int ok;
    Py_BEGIN_ALLOW_THREADS
    ok = start(d, (const unsigned char *)buf.buf, (size_t)buf.len, scale_denom, gray, x, y, w, h);
    Py_END_ALLOW_THREADS
    if (ok != 0) {
        fail(d);
        goto done;
    }
    size_t nbytes = (size_t)d->w * d->h * d->channels;
    if (out_obj != Py_None) {
        if (PyObject_GetBuffer(out_obj, &outbuf, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) != 0) {
            goto done;
        }
        if ((size_t)outbuf.len < nbytes) {
            PyErr_Format(PyExc_ValueError, "out holds %zd bytes, the region needs %zu", outbuf.len, nbytes);
            goto done;
        }
        target = out_obj;
        Py_INCREF(target);
    } else {
        target = PyByteArray_FromStringAndSize(NULL, (Py_ssize_t)nbytes);
        if (target == NULL) {
            goto done;
        }
    }
    unsigned char *dst = out_obj != Py_None ? (unsigned char *)outbuf.buf : (unsigned char *)PyByteArray_AS_STRING(target);
    if (d->crop_x != d->x || d->crop_w != d->w) {
        row = PyMem_RawMalloc((size_t)BATCH_ROWS * d->crop_w * d->channels);
        if (row == NULL) {
            PyErr_NoMemory();
            goto done;
        }
    }
    Py_BEGIN_ALLOW_THREADS
    ok = read_region(d, dst, row);
    Py_END_ALLOW_THREADS
    if (ok != 0) {
        fail(d);
        goto done;
    }
    result = Py_BuildValue("(OIII)", target, d->h, d->w, (unsigned int)d->channels);
done:
    Py_XDECREF(target);
    if (outbuf.obj != NULL) {
        PyBuffer_Release(&outbuf);
    }
    PyMem_RawFree(row);
    if (d->created) {
        jpeg_destroy_decompress(&d->cinfo);
    }
    PyMem_RawFree(d);
    PyBuffer_Release(&buf);
    return result;
}

static PyMethodDef methods[] = {
    {"header", py_header, METH_VARARGS, "header(data) -> (width, height, components) of a JPEG as stored"},
    {"decode", py_decode, METH_VARARGS,
     "decode(data, x, y, w, h, scale_denom, gray, out) -> (buffer, height, width, channels)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_turbo", "Cropped and DCT-scaled JPEG decoding (libjpeg-turbo).", -1, methods,
};

PyMODINIT_FUNC PyInit__turbo(void) {
    PyObject *m = PyModule_Create(&module);
    if (m != NULL) {
        PyModule_AddStringConstant(m, "LIBJPEG_TURBO_VERSION", STRINGIFY(LIBJPEG_TURBO_VERSION));
    }
    return m;
}
