/*
 * The lecture's GLUT program (colormat: a lit sphere whose diffuse color
 * follows glColor through GL_COLOR_MATERIAL, changed by mouse clicks), kept
 * verbatim in init / display / reshape / mouse / keyboard, with the minimum
 * added to run it headless for parity tests.
 *
 * Build:  cc -O2 -o lecture tests/gl/lecture.c -lglut -lGLU -lGL -lm
 * Run:    xvfb-run -a -s "-screen 0 1024x768x24" ./lecture OUT_PREFIX [CLICKS]
 *
 *   CLICKS is a string of L, M, R (left, middle, right). Each letter calls the
 *   program's own mouse(button, GLUT_DOWN, 0, 0) handler, as a click would.
 *
 * Output: OUT_PREFIX_0.ppm is the first frame GLUT displays, OUT_PREFIX_k.ppm
 * the frame displayed after the k-th click. Each is a binary PPM (P6, maxval
 * 255) of the 500x500 window read back with glReadPixels(GL_RGB,
 * GL_UNSIGNED_BYTE), pack alignment 1, after glFinish. GL returns the bottom
 * row first; the PPM is written TOP ROW FIRST (as an image viewer shows it).
 * After each frame one line "frame K diffuse R G B A" (the diffuseMaterial
 * array, %.9g) is printed, and at the end the lines
 * "GL_RENDERER: ..." and "GL_VERSION: ..." on stdout. Exit status 0 on success.
 *
 * Control flow: instead of glutMainLoop (which never returns), main runs
 * freeglut's glutMainLoopEvent until GLUT has called the display callback
 * (through a small wrapper that calls the lecture's display() unchanged and
 * then reads the frame back). The frames are therefore the frames GLUT itself
 * draws for this program's state, after its own reshape call.
 */
#include <GL/glut.h>
#include <GL/freeglut_ext.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ---- the lecture's program, verbatim (main below is adapted) ---- */
GLfloat diffuseMaterial[4] = { 0.5, 0.5, 0.5, 1.0 };
void init(void) {
    GLfloat mat_specular[] = { 1.0, 1.0, 1.0, 1.0 };
    GLfloat light_position[] = { 1.0, 1.0, 1.0, 0.0 };
    glClearColor (0.0, 0.0, 0.0, 0.0);
    glShadeModel (GL_SMOOTH);
    glEnable(GL_DEPTH_TEST);
    glMaterialfv(GL_FRONT, GL_DIFFUSE, diffuseMaterial);
    glMaterialfv(GL_FRONT, GL_SPECULAR, mat_specular);
    glMaterialf(GL_FRONT, GL_SHININESS, 25.0);
    glLightfv(GL_LIGHT0, GL_POSITION, light_position);
    glEnable(GL_LIGHTING);
    glEnable(GL_LIGHT0);
    glColorMaterial(GL_FRONT, GL_DIFFUSE);
    glEnable(GL_COLOR_MATERIAL);
}
void display(void) {
    glClear(GL_COLOR_BUFFER_BIT | GL_DEPTH_BUFFER_BIT);
    glutSolidSphere(1.0, 20, 16);
    glFlush ();
}
void reshape (int w, int h) {
    glViewport (0, 0, (GLsizei) w, (GLsizei) h);
    glMatrixMode (GL_PROJECTION);
    glLoadIdentity();
    if (w <= h) glOrtho (-1.5, 1.5, -1.5*(GLfloat)h/(GLfloat)w, 1.5*(GLfloat)h/(GLfloat)w, -10.0, 10.0);
    else glOrtho (-1.5*(GLfloat)w/(GLfloat)h, 1.5*(GLfloat)w/(GLfloat)h, -1.5, 1.5, -10.0, 10.0);
    glMatrixMode(GL_MODELVIEW);
    glLoadIdentity();
}
void mouse(int button, int state, int x, int y) {
    switch (button) {
        case GLUT_LEFT_BUTTON: if (state == GLUT_DOWN) { diffuseMaterial[0] += 0.1; if (diffuseMaterial[0] > 1.0) diffuseMaterial[0] = 0.0; glColor4fv(diffuseMaterial); glutPostRedisplay(); } break;
        case GLUT_MIDDLE_BUTTON: if (state == GLUT_DOWN) { diffuseMaterial[1] += 0.1; if (diffuseMaterial[1] > 1.0) diffuseMaterial[1] = 0.0; glColor4fv(diffuseMaterial); glutPostRedisplay(); } break;
        case GLUT_RIGHT_BUTTON: if (state == GLUT_DOWN) { diffuseMaterial[2] += 0.1; if (diffuseMaterial[2] > 1.0) diffuseMaterial[2] = 0.0; glColor4fv(diffuseMaterial); glutPostRedisplay(); } break;
        default: break;
    }
}
void keyboard(unsigned char key, int x, int y) { switch (key) { case 27: exit(0); break; } }
/* ---- end of the lecture's code ---- */

/* ---- headless test harness ---- */
static const char *out_prefix = "frame";
static int frames_written = 0;

static void write_frame(void)
{
    GLint vp[4];
    int w, h, row;
    unsigned char *pix;
    char name[4096];
    FILE *f;

    glGetIntegerv(GL_VIEWPORT, vp);
    w = glutGet(GLUT_WINDOW_WIDTH);
    h = glutGet(GLUT_WINDOW_HEIGHT);
    pix = (unsigned char *) malloc((size_t) w * h * 3);
    if (!pix) { fprintf(stderr, "out of memory\n"); exit(3); }
    glFinish();
    glPixelStorei(GL_PACK_ALIGNMENT, 1);
    glReadBuffer(GL_FRONT);          /* single-buffered: the frame is in front */
    glReadPixels(0, 0, w, h, GL_RGB, GL_UNSIGNED_BYTE, pix);
    if (glGetError() != GL_NO_ERROR) { fprintf(stderr, "glReadPixels failed\n"); exit(3); }
    snprintf(name, sizeof name, "%s_%d.ppm", out_prefix, frames_written);
    f = fopen(name, "wb");
    if (!f) { perror(name); exit(3); }
    fprintf(f, "P6\n%d %d\n255\n", w, h);
    for (row = h - 1; row >= 0; --row)          /* top row first */
        fwrite(pix + (size_t) row * w * 3, 1, (size_t) w * 3, f);
    fclose(f);
    free(pix);
    printf("frame %d diffuse %.9g %.9g %.9g %.9g viewport %d %d %d %d\n", frames_written,
           diffuseMaterial[0], diffuseMaterial[1], diffuseMaterial[2], diffuseMaterial[3],
           vp[0], vp[1], vp[2], vp[3]);
    frames_written++;
}

/* GLUT's display callback: the lecture's display(), then read the frame back. */
static void display_and_capture(void)
{
    display();
    write_frame();
}

/* Run GLUT's event processing until the display callback has run once more. */
static void wait_for_frame(int wanted)
{
    int spins;
    for (spins = 0; frames_written < wanted; ++spins) {
        if (spins > 20000) { fprintf(stderr, "no frame %d from GLUT\n", wanted - 1); exit(4); }
        glutMainLoopEvent();
    }
}

int main(int argc, char** argv) {
    const char *clicks = "";
    int k;

    glutInit(&argc, argv);
    if (argc > 1) out_prefix = argv[1];
    if (argc > 2) clicks = argv[2];
    glutInitDisplayMode (GLUT_SINGLE | GLUT_RGB | GLUT_DEPTH);
    glutInitWindowSize (500, 500);
    glutInitWindowPosition (100, 100);
    glutCreateWindow (argv[0]);
    init ();
    glutDisplayFunc(display_and_capture); glutReshapeFunc(reshape); glutMouseFunc(mouse); glutKeyboardFunc(keyboard);

    wait_for_frame(1);                                /* the initial frame */
    for (k = 0; clicks[k]; ++k) {
        int button;
        switch (clicks[k]) {
            case 'L': case 'l': button = GLUT_LEFT_BUTTON; break;
            case 'M': case 'm': button = GLUT_MIDDLE_BUTTON; break;
            case 'R': case 'r': button = GLUT_RIGHT_BUTTON; break;
            default: fprintf(stderr, "click '%c' is not L, M or R\n", clicks[k]); return 2;
        }
        mouse(button, GLUT_DOWN, 0, 0);               /* the program's own handler */
        wait_for_frame(frames_written + 1);           /* GLUT redisplays */
    }
    printf("GL_RENDERER: %s\n", (const char *) glGetString(GL_RENDERER));
    printf("GL_VERSION: %s\n", (const char *) glGetString(GL_VERSION));
    fflush(stdout);
    return 0;
}
