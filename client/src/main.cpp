// mps: command-line client of mps-server.
//
//   mps [--server HOST:PORT] [--timeout S] [--json] [--token T] [--tls | --ca FILE]
//       [--cert FILE --key FILE] <command> ...
//
// Every call carries a deadline (--timeout) and, with --token (or $MPS_TOKEN), the header
// "authorization: Bearer T". On any error the exit status is non-zero and one line
// "mps: error: CODE: reason" goes to stderr.

#include <CLI/CLI.hpp>
#include <cstdlib>
#include <exception>
#include <iostream>

#include "commands.h"

using namespace mps::client;

int main(int argc, char** argv) {
  CLI::App app{"mps: multiresolution point-set surfaces, client of mps-server"};
  app.require_subcommand(1);
  app.fallthrough();
  GlobalOptions g;
  if (const char* env = std::getenv("MPS_SERVER")) g.server = env;
  app.add_option("--server", g.server, "server HOST:PORT (default $MPS_SERVER or 127.0.0.1:50051)")
      ->multi_option_policy(CLI::MultiOptionPolicy::TakeLast);
  app.add_option("--timeout", g.timeout_seconds, "deadline of every call, seconds")
      ->capture_default_str()
      ->check(CLI::PositiveNumber)
      ->multi_option_policy(CLI::MultiOptionPolicy::TakeLast);
  app.add_flag("--json", g.json, "machine-readable output: one JSON object on stdout");
  app.add_option("--retries", g.retries,
                 "tries again after the server was unreachable or went away mid-call (reads and "
                 "analyses; a stream resumes where it stopped), at most N times")
      ->capture_default_str()
      ->check(CLI::Range(0, 100))
      ->multi_option_policy(CLI::MultiOptionPolicy::TakeLast);
  if (const char* env = std::getenv("MPS_TOKEN")) g.token = env;
  app.add_option("--token", g.token,
                 "send 'authorization: Bearer TOKEN' on every call, for a server with --tokens "
                 "(default $MPS_TOKEN)")
      ->type_name("TOKEN")
      ->multi_option_policy(CLI::MultiOptionPolicy::TakeLast);
  app.add_flag("--tls", g.tls,
               "connect with TLS, verifying the server with the system's roots (gRPC's "
               "roots.pem, or $GRPC_DEFAULT_SSL_ROOTS_FILE_PATH)");
  app.add_option("--ca", g.ca, "connect with TLS, verifying the server with these PEM roots")
      ->type_name("FILE")
      ->check(CLI::ExistingFile);
  CLI::Option* cert = app.add_option(
      "--cert", g.cert, "mutual TLS: this PEM client certificate (implies TLS; needs --key)")
      ->type_name("FILE")
      ->check(CLI::ExistingFile);
  CLI::Option* key =
      app.add_option("--key", g.key, "mutual TLS: the PEM private key of --cert")
          ->type_name("FILE")
          ->check(CLI::ExistingFile);
  cert->needs(key);
  key->needs(cert);

  UploadOptions upload;
  auto* c_upload = app.add_subcommand("upload", "upload a point set (.ply .drc .obj .off .xyz)");
  c_upload->add_option("FILE", upload.file, "point set file")->required();
  c_upload->add_option("--name", upload.name, "name shown by list (default: the file's stem)");
  c_upload->add_flag("--raw", upload.raw,
                     "send a .ply or .drc file's bytes unchanged (default: read it here and send "
                     "lossless Draco, or binary PLY when it has colours or other attributes; "
                     ".drc files go unchanged unless they have attributes)");
  c_upload->add_option("--bits", upload.bits,
                       "quantize positions to B bits (default lossless; not for a file with "
                       "attributes, which goes as lossless PLY)")
      ->check(CLI::Range(0, 30));

  AnalyzeOptions analyze;
  auto* c_analyze = app.add_subcommand("analyze", "analyse an uploaded point set into levels");
  c_analyze->add_option("ID", analyze.id, "hierarchy id")->required();
  c_analyze->add_option("--levels", analyze.levels,
                        "exactly N levels, input included (default: automatic depth, down to "
                        "--coarsest); refused with the reason when the shape cannot have them");
  c_analyze->add_option("--coarsest", analyze.coarsest,
                        "automatic depth: coarsen until the coarsest level has at most POINTS "
                        "(default 2000, or 1% of inputs above 200000 points)");
  c_analyze->add_option("--min-points", analyze.min_points,
                        "no level gets fewer points (default 100)");
  c_analyze->add_option("--k", analyze.k, "MLS neighbourhood size (default 12)");
  c_analyze->add_option("--scaling", analyze.scaling, "details: none | area | length")
      ->capture_default_str();
  c_analyze->add_option("--variant", analyze.variant, "synthesis: exact | fast")
      ->capture_default_str();
  c_analyze->add_option("--tile-points", analyze.tile_points,
                        "target points of a finest-level tile: a larger input is analysed tile "
                        "by tile (default: the server's, 1000000; at least 1000)");

  std::string info_id;
  std::uint64_t info_version = 0;
  auto* c_info = app.add_subcommand("info", "describe a hierarchy");
  c_info->add_option("ID", info_id, "hierarchy id")->required();
  c_info->add_option("--version", info_version,
                     "an older version still held (default: the current)");

  auto* c_list = app.add_subcommand(
      "list", "list the server's hierarchies (with tokens, those of the token's tenant)");

  const auto add_transfer = [](CLI::App* c, TransferOptions& t) {
    c->add_option("--mode", t.mode, "points | details")->capture_default_str();
    auto* lossless = c->add_flag("--lossless", t.lossless,
                                 "exact values (float64 on the wire; .drc files are float32, "
                                 "which Debian's draco_decoder turns into PLY)");
    c->add_option("--bits", t.bits, "position quantization bits (the server's limit is 20)")
        ->capture_default_str()
        ->check(CLI::Range(1, 30))
        ->excludes(lossless);
    c->add_option("--scale", t.scale, "band factors f0,f1,... for this transfer")
        ->delimiter(',');
    c->add_flag("--any-order", t.any_order,
                "let each level's points arrive in any order (points mode: Draco's kd-tree "
                "encoding, about 40 % fewer bytes when quantized; quantized details mode: tuples "
                "grouped by base vertex, in closed loop, about half the bytes); files then hold "
                "that order");
    c->add_flag("--spacing-bits", t.spacing_bits,
                "points mode: coarser levels get fewer position bits, the same error relative "
                "to their point spacing as the finest level (--bits)");
    c->add_option("--version", t.version,
                  "version to read, the current one or an older one still held (default: the "
                  "current)");
    c->add_option("--encoding", t.encoding,
                  "how levels sent as points travel: draco | raw32 | raw64 (raw float32 or "
                  "float64, little endian; raw32 cannot be lossless)")
        ->capture_default_str()
        ->check(CLI::IsMember({"draco", "raw32", "raw64"}));
    c->add_option("--attributes", t.attributes,
                  "what travels beside positions, comma-separated: positions, normals, colors, "
                  "a channel's name (mps info lists them) or all; positions alone leaves the "
                  "normals out (points mode only). Channels travel in Draco points mode; the "
                  "files written carry them (PLY red green blue uchar for 8-bit colour)")
        ->capture_default_str();
    c->add_option("--attribute-bits", t.attribute_bits,
                  "quantization bits of float channels such as intensity (0: exact; 8-bit "
                  "colour is always exact; the server's limit is 20)")
        ->capture_default_str()
        ->check(CLI::Range(0, 30));
  };

  FetchOptions fetch;
  auto* c_fetch = app.add_subcommand("fetch", "fetch one level into a .ply or .drc file");
  c_fetch->add_option("ID", fetch.id, "hierarchy id")->required();
  c_fetch->add_option("--level", fetch.level, "level (default: the finest)");
  c_fetch->add_option("--out", fetch.out, "FILE.ply or FILE.drc")->required();
  add_transfer(c_fetch, fetch.transfer);

  StreamOptions stream;
  auto* c_stream = app.add_subcommand(
      "stream", "stream levels coarse to fine, writing each as it arrives (DIR/level_L.ply)");
  c_stream->add_option("ID", stream.id, "hierarchy id")->required();
  c_stream->add_option("--out", stream.out_dir, "output folder")->required();
  c_stream->add_option("--start", stream.start, "first level")->capture_default_str();
  c_stream->add_option("--target", stream.target, "last level (default: the finest)");
  c_stream->add_flag("--follow", stream.follow,
                     "stay open and receive the levels again after each edit");
  c_stream->add_option("--versions", stream.versions,
                       "with --follow: stop after this many versions");
  c_stream->add_option("--until-version", stream.until_version,
                       "with --follow: stop once this version, or a later one, is complete");
  c_stream->add_flag("!--no-deltas", stream.deltas,
                     "with --follow: receive whole levels, not the changed points (deltas come "
                     "with --lossless or --encoding raw32|raw64)");
  c_stream->add_flag("--no-write", stream.no_write, "do not write files (measure only)");
  c_stream->add_option("--box", stream.box,
                       "x0,y0,z0,x1,y1,z1: only the points inside this box (the finest level "
                       "exactly; points mode: coarser ones with a margin of their MLS support, "
                       "with --follow only the versions whose edit reaches the box, as deltas "
                       "of the box's part of each level where deltas apply; --mode "
                       "details: each level's closure, what synthesizing the box reads, without "
                       "--any-order)")
      ->delimiter(',');
  c_stream->add_option("--spacing", stream.spacing,
                       "level of detail: each level only where the coarser one's point spacing "
                       "exceeds this length (whole levels up to the first fine enough)");
  c_stream->add_option("--camera", stream.camera,
                       "x,y,z,fov_degrees,viewport_height_px,max_error_px: level of detail for "
                       "a camera there, finer levels only where a coarser one's spacing would "
                       "exceed max_error_px on screen (mps.proto StreamLevelOfDetail)")
      ->delimiter(',');
  c_stream->add_option("--budget", stream.budget,
                       "with --spacing or --camera: at most this many points in all; levels "
                       "past it come empty");
  add_transfer(c_stream, stream.transfer);

  DeformOptions deform;
  auto* c_deform = app.add_subcommand(
      "deform", "deform a level by an affine transform, optionally in a region with fall-off");
  c_deform->add_option("ID", deform.id, "hierarchy id")->required();
  c_deform->add_option("--level", deform.level, "level to deform")->required();
  c_deform->add_option("--transform", deform.transform, "m00,m01,m02,m03,m10,...,m23 (3x4)")
      ->delimiter(',')
      ->required();
  c_deform->add_option("--center", deform.center, "region centre x,y,z")->delimiter(',');
  c_deform->add_option("--radius", deform.radius, "region radius");
  c_deform->add_option("--expect-version", deform.expect_version,
                       "refuse (ABORTED) unless the current version is V");
  c_deform->add_flag("--wait-for-levels", deform.wait_for_levels,
                     "answer after the finer levels are synthesized and checked (refusing a "
                     "deformation that would put one out of reach), not once the version is "
                     "durable");

  ScaleOptions scale;
  auto* c_scale = app.add_subcommand("scale", "commit band-scaling factors");
  c_scale->add_option("ID", scale.id, "hierarchy id")->required();
  c_scale->add_option("--factors", scale.factors, "f0,f1,... coarsest band first")
      ->delimiter(',')
      ->required();
  c_scale->add_flag("--scale-attributes", scale.scale_attributes,
                    "the factors scale the attribute details too (colour detail); without it "
                    "attributes are rebuilt exactly");
  c_scale->add_option("--expect-version", scale.expect_version,
                      "refuse (ABORTED) unless the current version is V");

  SetAttributeOptions set_attribute;
  auto* c_set_attribute = app.add_subcommand(
      "set-attribute",
      "set one attribute channel's values at chosen points of a level, as a new version "
      "(positions untouched; finer levels follow through the stored residuals; revert undoes "
      "it)");
  c_set_attribute->add_option("ID", set_attribute.id, "hierarchy id")->required();
  c_set_attribute->add_option("NAME", set_attribute.name,
                              "the channel, as info lists it: color, intensity, ...")
      ->required();
  c_set_attribute->add_option("VALUES", set_attribute.values,
                              "v0,v1,...: one tuple of the channel's components (3 or 4 for "
                              "colour, 0..255 for 8-bit) for every selected point, or one "
                              "tuple per --indices entry")
      ->delimiter(',')
      ->required();
  auto* set_box = c_set_attribute
                      ->add_option("--box", set_attribute.box,
                                   "x0,y0,z0,x1,y1,z1: the points inside (boundary included)")
                      ->delimiter(',')
                      ->expected(6);
  auto* set_sphere = c_set_attribute
                         ->add_option("--sphere", set_attribute.sphere,
                                      "cx,cy,cz,r: the points inside (boundary included)")
                         ->delimiter(',')
                         ->expected(4)
                         ->excludes(set_box);
  c_set_attribute->add_option("--indices", set_attribute.indices, "i,j,...: these points")
      ->delimiter(',')
      ->excludes(set_box)
      ->excludes(set_sphere);
  c_set_attribute->add_option("--level", set_attribute.level, "level to edit (default: the finest)");
  c_set_attribute->add_option("--expect-version", set_attribute.expect_version,
                              "refuse (ABORTED) unless the current version is V");

  RevertOptions revert;
  auto* c_revert = app.add_subcommand(
      "revert", "make a new version equal to an older one still held (undo)");
  c_revert->add_option("ID", revert.id, "hierarchy id")->required();
  c_revert->add_option("--to-version", revert.to_version, "version to copy")->required();
  c_revert->add_option("--expect-version", revert.expect_version,
                       "refuse (ABORTED) unless the current version is V");

  AddOptions add;
  auto* c_add = app.add_subcommand(
      "add", "add a scan to an analysed hierarchy: its finest level plus the file's points, "
             "analysed again, as a new version (revert undoes it)");
  c_add->add_option("ID", add.id, "hierarchy id")->required();
  c_add->add_option("FILE", add.file, "the scan: .ply, .drc, .xyz, .pts, .txt (as upload)")
      ->required();
  c_add->add_flag("--raw", add.raw, "send a .ply or .drc file's bytes unchanged");
  c_add->add_option("--expect-version", add.expect_version,
                    "refuse (ABORTED) unless the current version is V");

  EraseOptions erase;
  auto* c_erase = app.add_subcommand(
      "erase", "erase the finest level's points inside a box or a sphere (a point on its "
               "boundary is inside), analysed again as a new version (revert undoes it)");
  c_erase->add_option("ID", erase.id, "hierarchy id")->required();
  auto* erase_box = c_erase->add_option("--box", erase.box, "x0,y0,z0,x1,y1,z1: min and max corners")
                        ->delimiter(',')
                        ->expected(6);
  c_erase->add_option("--sphere", erase.sphere, "cx,cy,cz,r: centre and radius")
      ->delimiter(',')
      ->expected(4)
      ->excludes(erase_box);
  c_erase->add_option("--expect-version", erase.expect_version,
                      "refuse (ABORTED) unless the current version is V");

  std::string delete_id;
  auto* c_delete = app.add_subcommand("delete", "delete a hierarchy");
  c_delete->add_option("ID", delete_id, "hierarchy id")->required();

  ExportOptions export_options;
  auto* c_export = app.add_subcommand("export", "export a level as PLY, written by the server");
  c_export->add_option("ID", export_options.id, "hierarchy id")->required();
  c_export->add_option("--level", export_options.level, "level (default: the finest)");
  c_export->add_option("--version", export_options.version,
                       "an older version still held (default: the current)");
  c_export->add_option("--out", export_options.out, "FILE.ply")->required();
  c_export->add_flag("--ascii", export_options.ascii, "ascii PLY");

  GenerateOptions generate;
  auto* c_generate = app.add_subcommand(
      "generate", "write a built-in model: bumps (open, with a boundary) or blob (closed)");
  c_generate->add_option("--shape", generate.shape, "bumps | blob")->capture_default_str();
  c_generate->add_option("--points", generate.points, "about this many points")
      ->capture_default_str();
  c_generate->add_option("--out", generate.out, "FILE.ply or FILE.drc")->required();
  c_generate->add_flag("--colors", generate.colours,
                       "add 8-bit colour (red green blue): bands across the model's box");

  auto* c_health = app.add_subcommand("health", "query the server's standard health service");
  std::string health_service = "mps.v1.Mps";
  c_health->add_option("--service", health_service,
                       "service to check; \"\" for the server as a whole")
      ->capture_default_str();

  RenderCommandOptions render;
  auto* c_render = app.add_subcommand(
      "render", "draw levels of a hierarchy, or a local point-set file, as shaded splats (PNG), in their "
      "colours where they have them");
  c_render->add_option("SOURCE", render.source,
                       "hierarchy id, or a point-set file (.ply .drc .obj .off .xyz)")
      ->required();
  c_render->add_option("--level", render.levels,
                       "level L, or L1,L2,... side by side (default: the finest; ids only)")
      ->delimiter(',');
  c_render->add_option("--version", render.version, "version to read (default: the current)");
  c_render->add_option("--out", render.out, "FILE.png")->required();
  c_render->add_option("--width", render.width, "pixels per picture")
      ->capture_default_str()
      ->check(CLI::Range(1, 8192));
  c_render->add_option("--height", render.height, "pixels")
      ->capture_default_str()
      ->check(CLI::Range(1, 8192));
  c_render->add_option("--azimuth", render.azimuth,
                       "view direction, degrees about the up axis (from +x when z is up, from +z "
                       "when y is up)")
      ->capture_default_str();
  c_render->add_option("--elevation", render.elevation,
                       "view direction, degrees above the plane normal to the up axis")
      ->capture_default_str();
  c_render->add_option("--up", render.up, "axis that points up on the screen: x | y | z")
      ->capture_default_str();
  c_render->add_flag("--shaded", render.shaded,
                     "shaded clay even where the points have colours (drawn in their colours "
                     "otherwise)");

  try {
    app.parse(argc, argv);
  } catch (const CLI::CallForHelp& e) {
    return app.exit(e);
  } catch (const CLI::CallForAllHelp& e) {
    return app.exit(e);
  } catch (const CLI::ParseError& e) {
    std::cerr << "mps: error: " << e.what() << " (see --help)\n";
    return 2;
  }

  try {
    if (c_upload->parsed()) return run_upload(g, upload);
    if (c_analyze->parsed()) return run_analyze(g, analyze);
    if (c_info->parsed()) return run_info(g, info_id, info_version);
    if (c_list->parsed()) return run_list(g);
    if (c_fetch->parsed()) return run_fetch(g, fetch);
    if (c_stream->parsed()) return run_stream(g, stream);
    if (c_deform->parsed()) return run_deform(g, deform);
    if (c_scale->parsed()) return run_scale(g, scale);
    if (c_delete->parsed()) return run_delete(g, delete_id);
    if (c_revert->parsed()) return run_revert(g, revert);
    if (c_set_attribute->parsed()) return run_set_attribute(g, set_attribute);
    if (c_add->parsed()) return run_add(g, add);
    if (c_erase->parsed()) return run_erase(g, erase);
    if (c_export->parsed()) return run_export(g, export_options);
    if (c_generate->parsed()) return run_generate(g, generate);
    if (c_health->parsed()) return run_health(g, health_service);
    if (c_render->parsed()) return run_render(g, render);
  } catch (const std::exception& e) {
    std::cerr << "mps: error: " << e.what() << "\n";
    return 1;
  }
  return 2;
}
