"""mapstore reconstruct and export-colmap: the geometric layer."""

import json
from pathlib import Path

import click

from mapstore.evaluation import geometric as eval_geometric
from mapstore.geometry import sfm
from mapstore.geometry.chunks import CHUNK_FRAMES
from mapstore.stages import georegister as geo_mod
from mapstore.stages import reconstruct as reconstruct_mod
from mapstore.store import colmap
from mapstore.store.blobs import jsonable
from mapstore.store.store import Store

from .options import json_opt, quiet_opt, store_arg
from .progress import progress_bar


@click.command()
@store_arg
@click.option("--drive", "drives", multiple=True, required=True, help="Drive(s) to reconstruct into one model.")
@click.option("--matching", type=click.Choice(sfm.MATCHING), default="auto", show_default=True,
              help="Image pairs to match: auto (video order for a video, all pairs for a photo folder of up to 300 "
                   "images, GPS neighbours for a larger one), sequential (video order), spatial or custom (GPS "
                   "neighbours), exhaustive (all pairs), vocabtree (refused offline).")
@click.option("--camera-model", type=click.Choice(sfm.CAMERA_MODELS), default="auto", show_default=True,
              help="COLMAP camera model. auto: SIMPLE_RADIAL with no distortion, or RADIAL with its distortion "
                   f"refined once the field of view is wider than {sfm.WIDE_FOV_DEG:.0f} degrees; RADIAL, OPENCV "
                   "and OPENCV_FISHEYE have their distortion refined.")
@click.option("--focal-px", type=float, default=None,
              help="The camera's focal length in pixels, held fixed (else the video's metadata or the images' EXIF, "
                   "else estimated from the drive).")
@click.option("--refine-focal", is_flag=True,
              help="Let bundle adjustment refine a given focal (--focal-px, the video's or EXIF); a move beyond "
                   "2 % is warned about and mapped again with it fixed.")
@click.option("--max-features", type=int, default=None,
              help="SIFT features per image [default: 4096; 1200 on video frames under 960 px, which SIFT sees "
                   "upsampled].")
@click.option("--first-octave", type=click.IntRange(-1, 3), default=None,
              help="SIFT's first octave: -1 upsamples the frame (finer features, about 3x the time), 0 takes it as "
                   "it is [default: -1 for photos and video frames under 960 px, else 0].")
@click.option("--refine-distortion", is_flag=True, help="Refine lens distortion (calibrated-looking cameras only).")
@click.option("--mapper", type=click.Choice(["incremental", "global"]), default="incremental", show_default=True)
@click.option("--chunk-frames", type=click.IntRange(min=0), default=CHUNK_FRAMES, show_default=True,
              help="Map one drive of more key frames than 3 times this in overlapping chunks of this many, each "
                   "geo-registered, merged into one model (time grows with the drive's length, not faster). "
                   "0: one mapping run whatever the length.")
@click.option("--min-baseline-m", type=float, default=1.0, show_default=True,
              help="Keep reference frames at least this far apart (0: every frame).")
@click.option("--truth", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="A synthetic world's folder: report the camera position error against its true poses.")
@quiet_opt
@json_opt
def reconstruct(store, drives, matching, camera_model, focal_px, refine_focal, max_features, first_octave,
                refine_distortion, mapper, chunk_frames, min_baseline_m, truth, quiet, as_json):
    """Reconstruct drives with COLMAP, geo-register to WGS84, write the geometric layer."""
    with Store.open(store, write=True) as s, progress_bar(quiet) as cb:
        options = reconstruct_mod.ReconstructOptions(
            matching=matching, camera_model=camera_model, focal_px=focal_px, refine_focal=refine_focal,
            max_features=max_features, first_octave=first_octave, refine_distortion=refine_distortion, mapper=mapper,
            min_baseline_m=min_baseline_m, chunk_frames=chunk_frames)
        r = reconstruct_mod.run(s, list(drives), options, progress=cb)
        v = s.head()
        t = eval_geometric.cameras(s, truth) if truth else {}
    for w in r["warnings"]:
        click.echo(f"Warning: {w}", err=True)
    if as_json:
        click.echo(json.dumps(jsonable(dict(r, version=v, truth=t)), indent=1))
        return
    g = r["georegistration"]
    click.echo(f"registered {r['frames_registered']}/{r['frames_total']} reference frames (of {r['frames_ingested']} "
               f"ingested), {r['points']} points, "
               f"mean reprojection error {r['mean_reprojection_error_px']:.2f} px")
    for d, h in r["focal"].items():
        click.echo(f"focal of {d}: {h.get('refined_focal_px', h['focal_px']):.1f} px (start {h['focal_px']:.1f} px "
                   f"from the {h['method']})")
    click.echo(f"geo-registration residual: median {g['residual_median_m']:.2f} m, 90th percentile "
               f"{g['residual_p90_m']:.2f} m ({g['inliers']} inliers)")
    if r.get("chunks"):
        kept = sum(c["parts"] > 0 for c in r["chunks"])
        click.echo(f"mapped in {len(r['chunks'])} overlapping chunks ({kept} merged)")
    if t.get("matched"):
        click.echo(f"camera position error against truth: median {t['position_error_median_m']:.2f} m, "
                   f"90th percentile {t['position_error_p90_m']:.2f} m ({t['matched']} cameras)")
    click.echo(f"version {v}")


@click.command("export-colmap")
@store_arg
@click.argument("outdir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["text", "binary"]), default="text", show_default=True)
def export_colmap(store, outdir, fmt):
    """Write the store's COLMAP model (local ENU frame) to OUTDIR as a COLMAP model."""
    with Store.open(store) as s:
        n_img, n_pts = colmap.export_colmap(s, outdir, fmt)
    click.echo(f"wrote a COLMAP {fmt} model with {n_img} images and {n_pts} points to {outdir}")


@click.command()
@store_arg
@click.option("--drive", "drives", multiple=True, required=True,
              help="Later drive(s) of the same street whose GPS refines the geo-registration.")
@click.option("--every", type=click.IntRange(min=1), default=10, show_default=True,
              help="Register every N-th frame of each drive into the model.")
@click.option("--truth", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="A synthetic world's folder: report the camera position error before and after.")
@click.option("--with-map", is_flag=True,
              help="The map is built already: move its signs, belief, observations and changes with the model "
                   "(signs edited by hand stay).")
@quiet_opt
def georegister(store, drives, every, truth, with_map, quiet):
    """Geo-register the geometric layer with several drives' GPS (their independent biases average out)."""
    with Store.open(store, write=True) as s, progress_bar(quiet) as cb:
        before = s.head()
        r = geo_mod.run(s, list(drives), every=every, progress=cb, with_map=with_map)
        v = s.head()
        t = dict(before=eval_geometric.cameras(s, truth, at=before), after=eval_geometric.cameras(s, truth)) \
            if truth else None
    for d, e in r["drives"].items():
        click.echo(f"{d}: {e['registered']} frames registered, " +
                   (f"GPS offset {', '.join(f'{x:+.2f}' for x in e['offset_enu_m'])} m (E, N, U)"
                    if "offset_enu_m" in e else e["skipped"]))
    c = r["correction_enu_m"]
    click.echo(f"moved the geometric layer by {c[0]:+.2f} E, {c[1]:+.2f} N, {c[2]:+.2f} U m, turned it "
               f"{r['correction_heading_deg']:+.3f} degrees and scaled it by {r['correction_scale'] - 1:+.3%} "
               f"(the similarity that fits {r['drives_used']} drives' GPS)")
    if r.get("map_moved"):
        click.echo("moved with it: " + ", ".join(f"{n} {k}" for k, n in r["map_moved"].items()))
    if t and t["before"].get("matched"):
        click.echo(f"camera position error median {t['before']['position_error_median_m']:.2f} m -> "
                   f"{t['after']['position_error_median_m']:.2f} m")
    click.echo(f"version {v}")
