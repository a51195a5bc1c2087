/* Our own declaration of the LAMMPS plugin ABI (the wheel ships no lammpsplugin.h):
   a C struct {version, style, name, info, author, creator union, handle} and the
   registration callback, as documented in the LAMMPS developer guide (Developer_plugins). */
#ifndef LMPBUNDLE_PLUGIN_H
#define LMPBUNDLE_PLUGIN_H

extern "C" {
typedef void *(lmpbundle_factory1)(void *);
typedef void *(lmpbundle_factory2)(void *, int, char **);

typedef struct {
  const char *version;
  const char *style;
  const char *name;
  const char *info;
  const char *author;
  union {
    lmpbundle_factory1 *v1;
    lmpbundle_factory2 *v2;
  } creator;
  void *handle;
} lmpbundle_plugin_t;

typedef void (*lmpbundle_regfunc)(lmpbundle_plugin_t *, void *);

void lammpsplugin_init(void *lmp, void *handle, void *regfunc);
}

#endif
