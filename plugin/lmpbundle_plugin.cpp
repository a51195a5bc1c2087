// Registers fix bundle/contact, angle_style bundle/bend and the command bundle/minimize with LAMMPS.
#include "lmpbundle_plugin.h"

#include "angle_bundle_bend.h"
#include "bundle_minimize.h"
#include "fix_bundle_contact.h"
#include "lammps.h"

using namespace LAMMPS_NS;

static void *fix_creator(void *lmp, int argc, char **argv)
{
  return (void *) new FixBundleContact((LAMMPS *) lmp, argc, argv);
}

static void *command_creator(void *lmp)
{
  return (void *) new BundleMinimize((LAMMPS *) lmp);
}

static void *angle_creator(void *lmp)
{
  return (void *) new AngleBundleBend((LAMMPS *) lmp);
}

extern "C" void lammpsplugin_init(void *lmp, void *handle, void *regfunc)
{
  lmpbundle_regfunc reg = (lmpbundle_regfunc) regfunc;
  lmpbundle_plugin_t plugin;
  plugin.version = LMPBUNDLE_LAMMPS_VERSION;
  plugin.author = "lmpbundle developers";
  plugin.handle = handle;

  plugin.style = "fix";
  plugin.name = "bundle/contact";
  plugin.info = "lmpbundle: springs on the distance of closest contact between filaments";
  plugin.creator.v2 = (lmpbundle_factory2 *) &fix_creator;
  (*reg)(&plugin, lmp);

  plugin.style = "angle";
  plugin.name = "bundle/bend";
  plugin.info = "lmpbundle: bending (1 + cos theta) / r1, the paper's form";
  plugin.creator.v1 = (lmpbundle_factory1 *) &angle_creator;
  (*reg)(&plugin, lmp);

  plugin.style = "command";
  plugin.name = "bundle/minimize";
  plugin.info = "lmpbundle: preconditioned L-BFGS over the bundle's in-plane positions, any number of ranks";
  plugin.creator.v1 = (lmpbundle_factory1 *) &command_creator;
  (*reg)(&plugin, lmp);
}
