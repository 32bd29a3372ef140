"""Plots are written (Agg) from a design, with classic overlays and the trade-off panel."""

from identification.models import PlantModel
from tuning import ReferenceModel, design
from tuning.classic import classic_tunings
from tuning.plots import save_design_plots


def test_design_plot_png(tmp_path):
    model = PlantModel.double_integrator(0.1, 0.12)
    des = design(model, ReferenceModel.from_settling(3.0), method="paper", T="auto", tradeoff_points=3)
    path = save_design_plots(des, str(tmp_path / "d.png"), compare=[c.to_dict() for c in classic_tunings(model)])
    data = (tmp_path / "d.png").read_bytes()
    assert path.endswith("d.png") and data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
