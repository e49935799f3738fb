"""Named battery packs, each citing where its numbers come from, and the datasheet fields of
a cell (exactly the keys of a ``--params`` JSON file). The model is :mod:`quadjax.models.battery`."""

from __future__ import annotations

from quadjax.params import BatteryParams

#: The datasheet fields of a cell, exactly the keys of a ``--params`` JSON file.
DATASHEET_FIELDS = (
    "v_full", "v_exp", "q_exp", "v_nom", "q_nom", "q", "r", "i_typ", "v_cutoff", "series",
    "parallel",
)  # fmt: skip

#: Named packs. Each cites where its numbers come from.
PRESETS = {
    # The paper's pack (Sec. 2.2, docs/modelling.md §5): 6 cells of 3.6 V, 1.55 Ah in series. The paper
    # gives only V_nom and Q; the other points are MATLAB's Li-ion defaults (the battery
    # block's "Li-ion" preset: V_full = 1.164 V_nom, V_exp = 1.080 V_nom, Q_nom = 0.904 Q,
    # Q_exp = 0.049 Q, R = 0.01 V_nom / Q, nominal discharge current Q / 2.3 = 0.674 A);
    # cut-off 3.0 V per cell.
    "paper": BatteryParams(),
    # A common 4S 5000 mAh LiPo flight pack: 3.7 V nominal and 4.2 V full charge per cell,
    # the LiPo convention of every hobby pack's label, 3.3 V per cell as the cut-off a
    # flight controller's low-voltage alarm uses; the curve points are MATLAB's Li-ion
    # default ratios applied to 3.7 V / 5.0 Ah (V_exp = 1.080 V_nom, Q_nom = 0.904 Q,
    # Q_exp = 0.049 Q, I_typ = Q / 2.3), and R = 3 mOhm per cell, the order of the
    # internal resistance that pack checkers report for new 5000 mAh cells. Illustrative,
    # not one manufacturer's datasheet.
    "lipo_4s_5000": BatteryParams(
        v_full=4.2,
        v_exp=1.080 * 3.7,
        q_exp=0.049 * 5.0,
        v_nom=3.7,
        q_nom=0.904 * 5.0,
        q=5.0,
        r=0.003,
        i_typ=5.0 / 2.3,
        v_cutoff=3.3,
        series=4.0,
        parallel=1.0,
    ),  # fmt: skip
    # One Panasonic CGR18650DA cell (3.6 V, 2.45 Ah nominal, 2.33 Ah rated), the points
    # read off Panasonic's datasheet discharge curve at 0.2C as ns-3's generic battery
    # model ships them (src/energy/model/generic-battery-model.h, preset
    # PANASONIC_CGR18650DA_LION; ns-3's own test reaches the 3.0 V cut-off at 1C in a
    # little under 3459 s).
    "panasonic_cgr18650da": BatteryParams(
        v_full=4.17,
        v_exp=3.714,
        q_exp=1.74,
        v_nom=3.57,
        q_nom=2.14,
        q=2.33,
        r=0.083,
        i_typ=0.466,
        v_cutoff=3.0,
        series=1.0,
        parallel=1.0,
    ),  # fmt: skip
}
