/*
 * Capture exactly what freeglut's glutSolidSphere(radius, slices, stacks)
 * sends to OpenGL, as a reference for a re-implementation of its vertex
 * order, normals and triangle-strip triangulation.
 *
 * Build:  cc -O2 -rdynamic -o glut_feedback tests/gl/glut_feedback.c -lglut -lGL -ldl -lm
 * Run:    xvfb-run -a -s "-screen 0 1024x768x24" ./glut_feedback RADIUS SLICES STACKS OUT.txt [FLAT.ppm]
 *
 * Two independent captures:
 *
 * 1. Interception. This executable defines glVertexPointer, glNormalPointer,
 *    glDrawElements and glDrawArrays (exported with -rdynamic), so freeglut's
 *    calls land here first; each records its arguments and the arrays it
 *    points to, then forwards to libGL's function (dlsym(RTLD_NEXT)). This
 *    gives the exact float32 vertex and normal arrays and the index list and
 *    primitive mode of every draw call, in order.
 *
 * 2. GL feedback (glRenderMode(GL_FEEDBACK), GL_3D_COLOR): the triangles GL
 *    itself assembles from those draw calls, in rasterization order, each
 *    vertex in the order GL reports it. The projection is
 *    glOrtho(-2r, 2r, -2r, 2r, -2r, 2r) with the modelview the identity and a
 *    1000x1000 viewport, so a window position maps back to the object
 *    position, (xw / 500 - 1) * 2r etc.; each feedback vertex is matched to
 *    the nearest intercepted vertex. Lighting encodes each vertex's normal in
 *    its color (ambient and emission 0; three directional lights along +x,
 *    +y, +z with red, green, blue diffuse give color = max(n, 0) per
 *    component; a second pass with the lights negated gives max(-n, 0)), so
 *    the normal GL lit each vertex with is pass1 - pass2.
 *    Mesa's feedback does NOT apply GL_FLAT (each feedback vertex keeps its
 *    own color), so feedback cannot show the provoking vertex; instead:
 *
 * 3. Optionally (FLAT.ppm given) a real frame of glutSolidSphere with
 *    GL_FLAT in the lecture's scene (ortho -1.5..1.5, -10..10, 500x500, light
 *    (1,1,1,0), front diffuse 0.5, specular 1, shininess 25, no color
 *    material, depth test), written top row first as a P6 PPM, to compare
 *    with a re-implementation drawn with flat shading (which shows which
 *    vertex of each triangle GL took the color from).
 *
 * Output (text, one record per line, numbers %.9g so float32 round-trips):
 *   glutSolidSphere RADIUS SLICES STACKS
 *   GL_RENDERER <string>
 *   GL_VERSION <string>
 *   vertices N                       then N lines: x y z nx ny nz
 *   draws M                          then M lines: MODE COUNT i0 i1 ... (MODE is
 *                                    TRIANGLE_STRIP / TRIANGLES / ...; for
 *                                    glDrawArrays the indices are first..first+count-1)
 *   feedback_triangles T             then T lines: a b c
 *                                    intercepted-vertex indices of the feedback
 *                                    polygon's vertices, in the order GL reports
 *                                    them (for a strip: (i, i+1, i+2) for even
 *                                    triangles i, (i+1, i, i+2) for odd ones)
 *   feedback_max_position_error E    max |feedback position - matched vertex|
 *   feedback_max_normal_error E      max |normal decoded from color - intercepted normal|
 *   feedback_non_triangle_polygons K polygons with vertex count != 3 (should be 0)
 *   end
 */
#define _GNU_SOURCE
#include <GL/glut.h>
#include <GL/freeglut_ext.h>
#include <dlfcn.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ---------------- interception ---------------- */

static int capturing = 0;

static const GLfloat *cur_vertex_ptr = NULL, *cur_normal_ptr = NULL;
static GLint cur_vertex_size = 0;
static GLenum cur_vertex_type = 0, cur_normal_type = 0;
static GLsizei cur_vertex_stride = 0, cur_normal_stride = 0;

#define MAX_VERTS 200000
#define MAX_DRAWS 4096
#define MAX_IDX 1000000
static float cap_pos[MAX_VERTS][3], cap_nrm[MAX_VERTS][3];
static int cap_nverts = 0;             /* highest index seen + 1 */
static const GLfloat *cap_vertex_base = NULL;
static GLenum draw_mode[MAX_DRAWS];
static int draw_start[MAX_DRAWS], draw_count[MAX_DRAWS];
static unsigned int all_idx[MAX_IDX];
static int ndraws = 0, nidx = 0;
static int capture_error = 0;

static void *real(const char *name)
{
    void *p = dlsym(RTLD_NEXT, name);
    if (!p) { fprintf(stderr, "dlsym(%s) failed\n", name); exit(5); }
    return p;
}

void glVertexPointer(GLint size, GLenum type, GLsizei stride, const GLvoid *ptr)
{
    static void (*f)(GLint, GLenum, GLsizei, const GLvoid *) = NULL;
    if (!f) f = real("glVertexPointer");
    if (capturing) {
        cur_vertex_ptr = (const GLfloat *) ptr; cur_vertex_size = size;
        cur_vertex_type = type; cur_vertex_stride = stride;
    }
    f(size, type, stride, ptr);
}

void glNormalPointer(GLenum type, GLsizei stride, const GLvoid *ptr)
{
    static void (*f)(GLenum, GLsizei, const GLvoid *) = NULL;
    if (!f) f = real("glNormalPointer");
    if (capturing) {
        cur_normal_ptr = (const GLfloat *) ptr; cur_normal_type = type; cur_normal_stride = stride;
    }
    f(type, stride, ptr);
}

static void record_vertex(unsigned int i)
{
    if (cur_vertex_type != GL_FLOAT || cur_vertex_size != 3 || (cur_vertex_stride != 0 && cur_vertex_stride != 12)
        || cur_normal_type != GL_FLOAT || (cur_normal_stride != 0 && cur_normal_stride != 12)
        || !cur_vertex_ptr || !cur_normal_ptr || i >= MAX_VERTS) {
        capture_error = 1;
        return;
    }
    if (cap_vertex_base && cap_vertex_base != cur_vertex_ptr) capture_error = 2;  /* arrays changed */
    cap_vertex_base = cur_vertex_ptr;
    memcpy(cap_pos[i], cur_vertex_ptr + 3 * i, sizeof cap_pos[i]);
    memcpy(cap_nrm[i], cur_normal_ptr + 3 * i, sizeof cap_nrm[i]);
    if ((int) i + 1 > cap_nverts) cap_nverts = (int) i + 1;
}

static void record_draw(GLenum mode, int count, const unsigned int *idx, int first)
{
    int k;
    if (ndraws >= MAX_DRAWS || nidx + count > MAX_IDX) { capture_error = 3; return; }
    draw_mode[ndraws] = mode; draw_start[ndraws] = nidx; draw_count[ndraws] = count;
    for (k = 0; k < count; ++k) {
        unsigned int i = idx ? idx[k] : (unsigned int) (first + k);
        all_idx[nidx++] = i;
        record_vertex(i);
    }
    ndraws++;
}

void glDrawElements(GLenum mode, GLsizei count, GLenum type, const GLvoid *indices)
{
    static void (*f)(GLenum, GLsizei, GLenum, const GLvoid *) = NULL;
    if (!f) f = real("glDrawElements");
    if (capturing) {
        unsigned int *tmp = (unsigned int *) malloc(sizeof(unsigned int) * (count > 0 ? count : 1));
        int k;
        for (k = 0; k < count; ++k) {
            if (type == GL_UNSIGNED_SHORT) tmp[k] = ((const GLushort *) indices)[k];
            else if (type == GL_UNSIGNED_INT) tmp[k] = ((const GLuint *) indices)[k];
            else if (type == GL_UNSIGNED_BYTE) tmp[k] = ((const GLubyte *) indices)[k];
            else capture_error = 4;
        }
        record_draw(mode, count, tmp, 0);
        free(tmp);
    }
    f(mode, count, type, indices);
}

void glDrawArrays(GLenum mode, GLint first, GLsizei count)
{
    static void (*f)(GLenum, GLint, GLsizei) = NULL;
    if (!f) f = real("glDrawArrays");
    if (capturing) record_draw(mode, count, NULL, first);
    f(mode, first, count);
}

static const char *mode_name(GLenum m)
{
    switch (m) {
        case GL_TRIANGLES: return "TRIANGLES";
        case GL_TRIANGLE_STRIP: return "TRIANGLE_STRIP";
        case GL_TRIANGLE_FAN: return "TRIANGLE_FAN";
        case GL_QUADS: return "QUADS";
        case GL_QUAD_STRIP: return "QUAD_STRIP";
        case GL_POLYGON: return "POLYGON";
        default: return "OTHER";
    }
}

/* ---------------- feedback ---------------- */

#define FB_SIZE (1 << 22)
static GLfloat fb[FB_SIZE];
#define MAX_TRIS 400000
static int tri_v[MAX_TRIS][3];
static float tri_col[2][MAX_TRIS][3][3];   /* pass, triangle, vertex, rgb */
static int ntris = 0, non_triangles = 0;
static double max_pos_err = 0.0;

static double radius;
static int slices, stacks;

static void set_lights(float sign)
{
    GLfloat zero[4] = { 0, 0, 0, 1 };
    GLfloat white[4] = { 1, 1, 1, 1 };
    int k;
    glLightModelfv(GL_LIGHT_MODEL_AMBIENT, zero);
    glMaterialfv(GL_FRONT_AND_BACK, GL_AMBIENT, zero);
    glMaterialfv(GL_FRONT_AND_BACK, GL_EMISSION, zero);
    glMaterialfv(GL_FRONT_AND_BACK, GL_SPECULAR, zero);
    glMaterialfv(GL_FRONT_AND_BACK, GL_DIFFUSE, white);
    for (k = 0; k < 3; ++k) {
        GLfloat pos[4] = { 0, 0, 0, 0 }, col[4] = { 0, 0, 0, 1 };
        pos[k] = sign; col[k] = 1;
        glLightfv(GL_LIGHT0 + k, GL_POSITION, pos);   /* modelview is the identity */
        glLightfv(GL_LIGHT0 + k, GL_DIFFUSE, col);
        glLightfv(GL_LIGHT0 + k, GL_SPECULAR, zero);
        glLightfv(GL_LIGHT0 + k, GL_AMBIENT, zero);
        glEnable(GL_LIGHT0 + k);
    }
    glEnable(GL_LIGHTING);
}

static int nearest_vertex(const float p[3], double *err)
{
    int i, best = -1;
    double bd = 1e300;
    for (i = 0; i < cap_nverts; ++i) {
        double dx = p[0] - cap_pos[i][0], dy = p[1] - cap_pos[i][1], dz = p[2] - cap_pos[i][2];
        double d = dx * dx + dy * dy + dz * dz;
        if (d < bd) { bd = d; best = i; }
    }
    *err = sqrt(bd);
    return best;
}

static void feedback_pass(int pass, GLenum shade, float sign)
{
    GLint n;
    int k = 0, t = 0;
    glViewport(0, 0, 1000, 1000);
    glMatrixMode(GL_PROJECTION);
    glLoadIdentity();
    glOrtho(-2 * radius, 2 * radius, -2 * radius, 2 * radius, -2 * radius, 2 * radius);
    glMatrixMode(GL_MODELVIEW);
    glLoadIdentity();
    glShadeModel(shade);
    glDisable(GL_CULL_FACE);
    set_lights(sign);
    glFeedbackBuffer(FB_SIZE, GL_3D_COLOR, fb);
    glRenderMode(GL_FEEDBACK);
    glutSolidSphere(radius, slices, stacks);
    n = glRenderMode(GL_RENDER);
    if (n < 0) { fprintf(stderr, "feedback buffer overflow\n"); exit(6); }
    while (k < n) {
        int token = (int) fb[k++];
        if (token == GL_POLYGON_TOKEN) {
            int nv = (int) fb[k++], j;
            if (nv != 3) { non_triangles += (pass == 0); k += nv * 7; continue; }
            if (t >= MAX_TRIS) { fprintf(stderr, "too many triangles\n"); exit(6); }
            for (j = 0; j < 3; ++j) {
                float xw = fb[k], yw = fb[k + 1], zw = fb[k + 2];
                if (pass == 0) {
                    float p[3];
                    double err;
                    p[0] = (float) ((xw / 500.0 - 1.0) * 2 * radius);
                    p[1] = (float) ((yw / 500.0 - 1.0) * 2 * radius);
                    p[2] = (float) (-(2.0 * zw - 1.0) * 2 * radius);
                    tri_v[t][j] = nearest_vertex(p, &err);
                    if (err > max_pos_err) max_pos_err = err;
                }
                tri_col[pass][t][j][0] = fb[k + 3];
                tri_col[pass][t][j][1] = fb[k + 4];
                tri_col[pass][t][j][2] = fb[k + 5];
                k += 7;
            }
            t++;
        } else if (token == GL_POINT_TOKEN || token == GL_BITMAP_TOKEN || token == GL_DRAW_PIXEL_TOKEN
                   || token == GL_COPY_PIXEL_TOKEN) {
            k += 7;
        } else if (token == GL_LINE_TOKEN || token == GL_LINE_RESET_TOKEN) {
            k += 14;
        } else if (token == GL_PASS_THROUGH_TOKEN) {
            k += 1;
        } else {
            fprintf(stderr, "unknown feedback token %d\n", token);
            exit(6);
        }
    }
    if (pass == 0) ntris = t;
    else if (t != ntris) { fprintf(stderr, "feedback passes disagree: %d vs %d triangles\n", t, ntris); exit(6); }
}

/* The lecture's scene, but GL_FLAT and no color material, into the window. */
static void write_flat_frame(const char *path)
{
    GLfloat diffuse[4] = { 0.5, 0.5, 0.5, 1.0 }, specular[4] = { 1, 1, 1, 1 };
    GLfloat light_position[4] = { 1, 1, 1, 0 };
    GLfloat white[4] = { 1, 1, 1, 1 }, black[4] = { 0, 0, 0, 1 };
    unsigned char *pix;
    int row, w = 500, h = 500;
    FILE *f;

    glClearColor(0, 0, 0, 0);
    glShadeModel(GL_FLAT);
    glEnable(GL_DEPTH_TEST);
    glDepthFunc(GL_LESS);
    glDisable(GL_COLOR_MATERIAL);
    glMaterialfv(GL_FRONT, GL_DIFFUSE, diffuse);
    glMaterialfv(GL_FRONT, GL_SPECULAR, specular);
    glMaterialf(GL_FRONT, GL_SHININESS, 25.0);
    glMatrixMode(GL_MODELVIEW);
    glLoadIdentity();
    glLightfv(GL_LIGHT0, GL_POSITION, light_position);
    glLightfv(GL_LIGHT0, GL_DIFFUSE, white);
    glLightfv(GL_LIGHT0, GL_SPECULAR, white);
    glEnable(GL_LIGHTING);
    glEnable(GL_LIGHT0);
    glViewport(0, 0, w, h);
    glMatrixMode(GL_PROJECTION);
    glLoadIdentity();
    glOrtho(-1.5, 1.5, -1.5, 1.5, -10.0, 10.0);
    glMatrixMode(GL_MODELVIEW);
    glLoadIdentity();
    glClear(GL_COLOR_BUFFER_BIT | GL_DEPTH_BUFFER_BIT);
    glutSolidSphere(radius, slices, stacks);
    glFinish();

    pix = (unsigned char *) malloc((size_t) w * h * 3);
    glPixelStorei(GL_PACK_ALIGNMENT, 1);
    glReadBuffer(GL_FRONT);
    glReadPixels(0, 0, w, h, GL_RGB, GL_UNSIGNED_BYTE, pix);
    f = fopen(path, "wb");
    if (!f) { perror(path); exit(3); }
    fprintf(f, "P6\n%d %d\n255\n", w, h);
    for (row = h - 1; row >= 0; --row)          /* top row first */
        fwrite(pix + (size_t) row * w * 3, 1, (size_t) w * 3, f);
    fclose(f);
    free(pix);
    (void) black;
}

static void display(void) { }

int main(int argc, char **argv)
{
    FILE *out;
    int i, j, t;
    double max_n_err = 0.0;

    glutInit(&argc, argv);
    if (argc < 5) {
        fprintf(stderr, "usage: %s RADIUS SLICES STACKS OUT.txt [FLAT.ppm]\n", argv[0]);
        return 2;
    }
    radius = atof(argv[1]); slices = atoi(argv[2]); stacks = atoi(argv[3]);
    glutInitDisplayMode(GLUT_SINGLE | GLUT_RGB | GLUT_DEPTH);
    glutInitWindowSize(500, 500);
    glutInitWindowPosition(0, 0);
    glutCreateWindow("glut_feedback");
    glutDisplayFunc(display);
    for (i = 0; i < 50; ++i) glutMainLoopEvent();   /* let the window map */

    /* 1. interception */
    capturing = 1;
    glutSolidSphere(radius, slices, stacks);
    capturing = 0;
    glFinish();
    if (capture_error) { fprintf(stderr, "interception failed (code %d)\n", capture_error); return 5; }
    if (ndraws == 0) { fprintf(stderr, "interception saw no draw calls\n"); return 5; }

    /* 3. the flat frame (before the feedback passes change the lights) */
    if (argc > 5) write_flat_frame(argv[5]);

    /* 2. feedback: normals encoded as +colors and -colors */
    feedback_pass(0, GL_SMOOTH, 1.0f);
    feedback_pass(1, GL_SMOOTH, -1.0f);

    out = fopen(argv[4], "w");
    if (!out) { perror(argv[4]); return 3; }
    fprintf(out, "glutSolidSphere %.17g %d %d\n", radius, slices, stacks);
    fprintf(out, "GL_RENDERER %s\n", (const char *) glGetString(GL_RENDERER));
    fprintf(out, "GL_VERSION %s\n", (const char *) glGetString(GL_VERSION));
    fprintf(out, "vertices %d\n", cap_nverts);
    for (i = 0; i < cap_nverts; ++i)
        fprintf(out, "%.9g %.9g %.9g %.9g %.9g %.9g\n", cap_pos[i][0], cap_pos[i][1], cap_pos[i][2],
                cap_nrm[i][0], cap_nrm[i][1], cap_nrm[i][2]);
    fprintf(out, "draws %d\n", ndraws);
    for (i = 0; i < ndraws; ++i) {
        fprintf(out, "%s %d", mode_name(draw_mode[i]), draw_count[i]);
        for (j = 0; j < draw_count[i]; ++j) fprintf(out, " %u", all_idx[draw_start[i] + j]);
        fprintf(out, "\n");
    }
    fprintf(out, "feedback_triangles %d\n", ntris);
    for (t = 0; t < ntris; ++t) {
        for (j = 0; j < 3; ++j) {
            int v = tri_v[t][j], c;
            for (c = 0; c < 3; ++c) {
                double ng = (double) tri_col[0][t][j][c] - (double) tri_col[1][t][j][c];
                double d = fabs(ng - (double) cap_nrm[v][c]);
                if (d > max_n_err) max_n_err = d;
            }
        }
        fprintf(out, "%d %d %d\n", tri_v[t][0], tri_v[t][1], tri_v[t][2]);
    }
    fprintf(out, "feedback_max_position_error %.9g\n", max_pos_err);
    fprintf(out, "feedback_max_normal_error %.9g\n", max_n_err);
    fprintf(out, "feedback_non_triangle_polygons %d\n", non_triangles);
    fprintf(out, "end\n");
    fclose(out);
    printf("vertices %d draws %d feedback_triangles %d max_pos_err %.3g max_normal_err %.3g\n",
           cap_nverts, ndraws, ntris, max_pos_err, max_n_err);
    printf("GL_RENDERER: %s\nGL_VERSION: %s\n", (const char *) glGetString(GL_RENDERER),
           (const char *) glGetString(GL_VERSION));
    return 0;
}
