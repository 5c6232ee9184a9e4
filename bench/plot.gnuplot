# Time against points for mps-bench. Called by the program:
#   gnuplot -e "scaling='X.dat'; models='Y.dat'; outfile='Z.png'" bench/plot.gnuplot
# scaling: points analysis_s synthesis_exact_s synthesis_fast_s peak_MiB (subsets of one model)
# models:  points ours_analysis_s ours_synthesis_s multiscale_analysis_s multiscale_synthesis_s name
if (!exists("scaling")) scaling = 'time_vs_points_scaling.dat'
if (!exists("models")) models = 'time_vs_points_models.dat'
if (!exists("outfile")) outfile = 'time_vs_points.png'

set terminal pngcairo size 1000,640 enhanced font 'DejaVu Sans,11'
set output outfile
set title 'mps: time against input size (2-core machine)'
set xlabel 'input points'
set ylabel 'seconds'
set key top left box opaque
set grid
set logscale xy
set format x '10^{%L}'
set datafile missing 'NaN'

plot scaling using 1:2 with linespoints lw 2 pt 7 lc rgb '#1f77b4' title 'analysis (happy-1m subsets)', \
     scaling using 1:3 with linespoints lw 2 pt 5 lc rgb '#ff7f0e' title 'synthesis, exact (subsets)', \
     scaling using 1:4 with linespoints lw 2 pt 9 lc rgb '#2ca02c' title 'synthesis, fast (subsets)', \
     models using 1:2 with points pt 6 ps 1.5 lc rgb '#1f77b4' title 'analysis, ours (each model)', \
     models using 1:3 with points pt 10 ps 1.5 lc rgb '#ff7f0e' title 'synthesis exact, ours (each model)', \
     models using 1:4 with points pt 4 ps 1.5 lc rgb '#d62728' title 'analysis, multiscale baseline', \
     models using 1:5 with points pt 8 ps 1.5 lc rgb '#9467bd' title 'synthesis, multiscale baseline', \
     scaling using 1:($1 * 1e-5) with lines dt 2 lc rgb '#777777' title 'linear reference (10 µs / point)'
