//! Autonomous runs: proposing, approving (operators), live progress, pause and abort, history.

use leptos::prelude::*;

use crate::draw::{ErrorChart, Sparkline};
use crate::live::LiveLink;
use crate::pages::widgets::{ERROR_WITH_SPILL, NumberField, ProposalsSelect, mm};
use crate::wire::{
    CemSettings, GoalRequest, GoalTarget, Grid, ModelsInfo, RegionChoice, Remainder, RunInfo,
    RunProposal, RunState, SavedGoal,
};

/// The loaded models (for the pickers), fetched once per page.
pub fn models_resource() -> RwSignal<Option<ModelsInfo>> {
    let models = RwSignal::new(None);
    Effect::new(move |_| {
        leptos::task::spawn_local(async move {
            if let Ok(info) = crate::api::get::<ModelsInfo>("/api/models").await {
                models.set(Some(info));
            }
        });
    });
    models
}

/// The run book, refreshed every second while the page is open (running runs also update
/// live through the cells' state messages).
fn runs_resource() -> (RwSignal<Vec<RunInfo>>, impl Fn() + Copy) {
    let runs = RwSignal::new(Vec::<RunInfo>::new());
    let refresh = move || {
        leptos::task::spawn_local(async move {
            if let Ok(list) = crate::api::get::<Vec<RunInfo>>("/api/runs").await {
                runs.set(list);
            }
        });
    };
    Effect::new(move |_| {
        refresh();
        if let Ok(handle) = set_interval_with_handle(refresh, std::time::Duration::from_secs(1)) {
            on_cleanup(move || handle.clear());
        }
    });
    (runs, refresh)
}

/// How a run stands, in words for operators.
pub(crate) fn state_label(state: RunState) -> &'static str {
    match state {
        RunState::Proposed => "awaiting approval",
        RunState::Approved => "starting",
        RunState::Running => "running",
        RunState::Paused => "paused",
        RunState::Finished => "finished",
        RunState::Aborted => "aborted",
        RunState::Withdrawn => "withdrawn",
        RunState::Failed => "failed",
    }
}

#[component]
pub fn RunsPage() -> impl IntoView {
    view! {
        <leptos_meta::Title text="Runs · scoopnet" />
        <section class="page" aria-labelledby="page-title">
            <h1 id="page-title">"Runs"</h1>
            <p class="lede">"Autonomous runs awaiting approval, running, and finished."</p>
            <RunsPanel cell=None />
        </section>
    }
}

/// Proposals, live runs and history; for one cell or all of them.
#[component]
pub fn RunsPanel(cell: Option<u8>) -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let (runs, refresh) = runs_resource();
    let models = models_resource();
    let error = RwSignal::new(None::<String>);
    let mine = move |run: &RunInfo| cell.is_none_or(|c| run.cell == c);
    let act = move |id: u64, verb: &'static str| {
        error.set(None);
        leptos::task::spawn_local(async move {
            let result = crate::api::call::<RunInfo>(
                "POST",
                &format!("/api/runs/{id}/{verb}"),
                &serde_json::json!({}),
            )
            .await;
            if let Err(failure) = result {
                error.set(Some(failure.message()));
            }
            refresh();
        });
    };
    let live = move |run: &RunInfo| {
        // A running run's newest progress comes with its cell's state.
        link.info(run.cell)
            .and_then(|i| i.run)
            .filter(|r| r.id == run.id)
            .unwrap_or_else(|| run.clone())
    };
    let select = move |keep: fn(RunState) -> bool| {
        move || {
            runs.get()
                .into_iter()
                .filter(|r| mine(r) && keep(r.state))
                .collect::<Vec<_>>()
        }
    };
    let pending = select(|s| s == RunState::Proposed);
    let running =
        select(|s| matches!(s, RunState::Approved | RunState::Running | RunState::Paused));
    let finished = select(RunState::is_over);
    view! {
        <Show when=move || link.is_operator()>
            <ProposeForm cell models on_done=move || refresh() error />
        </Show>
        <p class="error" role="alert">{move || error.get().unwrap_or_default()}</p>
        <h2>"Awaiting approval"</h2>
        <ul class="runs pending" aria-label="proposed runs">
            <For
                each=pending
                key=|r| (r.id, r.state as u8)
                let:run
            >
                <li class="panel run" data-run=run.id>
                    <span>{format!("Run {} · cell {} · {} × {} · CEM {}×{}", run.id, run.cell, run.actions, run.model, run.cem.candidates, run.cem.iterations)}</span>
                    <span class="muted">{format!("toward {}", run.goal)}</span>
                    <span class="muted">{format!("proposed by {}", run.proposed_by)}</span>
                    {run.comparison.map(|c| view! { <a href=format!("/compare/{c}")>{format!("part of comparison {c}")}</a> })}
                    <Show when=move || link.is_operator()>
                        <span class="approver">
                            {move || format!("approve as {}", link.me.get().map(|m| m.user).unwrap_or_default())}
                        </span>
                        <button class="primary" on:click=move |_| act(run.id, "approve")>"Approve"</button>
                        <button on:click=move |_| act(run.id, "withdraw")>"Withdraw"</button>
                    </Show>
                </li>
            </For>
        </ul>
        <h2>"Running"</h2>
        <ul class="runs running" aria-label="running runs">
            <For
                each=running
                key=|r| r.id
                let:run
            >
                {
                    let id = run.id;
                    let current = Signal::derive(move || live(&run));
                    let paused = move || current.get().state == RunState::Paused;
                    view! {
                        <li class="panel run" data-run=id>
                            <span>{move || { let r = current.get(); format!("Run {id} · cell {} · {}", r.cell, r.model) }}</span>
                            <progress max=move || current.get().actions value=move || current.get().done></progress>
                            <span class="num">{move || { let r = current.get(); format!("{}/{}", r.done, r.actions) }}</span>
                            <span class="num">{move || mm(current.get().errors_mm.last().copied())}</span>
                            <Sparkline values=Signal::derive(move || current.get().errors_mm) />
                            <span class="muted">{move || format!("approved by {}", current.get().approved_by.unwrap_or_default())}</span>
                            <Show when=move || link.is_operator()>
                                <button on:click=move |_| act(id, if paused() { "resume" } else { "pause" })>
                                    {move || if paused() { "Resume" } else { "Pause" }}
                                </button>
                                <button class="danger" on:click=move |_| act(id, "abort")>"Abort"</button>
                            </Show>
                        </li>
                    }
                }
            </For>
        </ul>
        <h2>"History"</h2>
        // A table wider than its panel (a tablet) scrolls inside it, never the page.
        <div class="table-scroll">
        <table class="history">
            <thead>
                <tr>
                    <th>"run"</th><th>"cell"</th><th>"model"</th><th>"goal"</th><th>"state"</th><th>"actions"</th>
                    <th title=ERROR_WITH_SPILL>"start"</th><th title=ERROR_WITH_SPILL>"final"</th><th title="the paper's plain tray L1 to the goal">"L1 (paper)"</th><th>"in-goal"</th><th>"approved by"</th><th>"error"</th>
                </tr>
            </thead>
            <tbody>
                <For
                    each=finished
                    key=|r| (r.id, r.state as u8)
                    let:run
                >
                    <tr data-run=run.id>
                        <td>{run.id}</td>
                        <td>{run.cell}</td>
                        <td>{run.model.clone()}</td>
                        <td>
                            {run.goal.clone()}
                            {run.comparison.map(|c| view! { " · " <a href=format!("/compare/{c}")>{format!("comparison {c}")}</a> })}
                        </td>
                        <td title=run.message.clone().unwrap_or_default()>{state_label(run.state)}</td>
                        <td class="num">{format!("{}/{}", run.done, run.actions)}</td>
                        <td class="num">{mm(run.start_error_mm)}</td>
                        <td class="num">{mm(run.final_metrics.as_ref().and_then(|m| m.error_mm))}</td>
                        <td class="num">{mm(run.final_metrics.as_ref().map(|m| m.l1_mm))}</td>
                        <td class="num">{mm(run.final_metrics.as_ref().and_then(|m| m.in_goal_mm))}</td>
                        <td>{run.approved_by.clone().unwrap_or_default()}</td>
                        <td><Sparkline values=Signal::derive(move || run.errors_mm.clone()) /></td>
                    </tr>
                </For>
            </tbody>
        </table>
        </div>
        <Show when=move || cell.is_none()>
            <ErrorChart series=Signal::derive(move || {
                runs.get()
                    .into_iter()
                    .filter(|r| r.state.is_over() && !r.errors_mm.is_empty())
                    .take(4)
                    .map(|r| (format!("run {} ({})", r.id, r.model), r.error_series()))
                    .collect()
            }) empty="No finished runs yet: the error curves of the last four appear here." />
        </Show>
    }
}

/// Propose a run: cell, model, actions, CEM settings.
#[component]
fn ProposeForm(
    cell: Option<u8>,
    models: RwSignal<Option<ModelsInfo>>,
    on_done: impl Fn() + Copy + Send + Sync + 'static,
    error: RwSignal<Option<String>>,
) -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let target = RwSignal::new(cell.unwrap_or(1));
    let model = RwSignal::new("heuristic".to_owned());
    let actions = RwSignal::new(100u32);
    let candidates = RwSignal::new(CemSettings::default().candidates);
    let iterations = RwSignal::new(CemSettings::default().iterations);
    let proposals = RwSignal::new(CemSettings::default().proposals);
    // The goal: the cell's own (empty name) or a saved one.
    let goal_name = RwSignal::new(String::new());
    let saved = RwSignal::new(Vec::<SavedGoal>::new());
    Effect::new(move |_| {
        leptos::task::spawn_local(async move {
            if let Ok(list) = crate::api::get::<Vec<SavedGoal>>("/api/goals").await {
                saved.set(list);
            }
        });
    });
    let submit = move |ev: leptos::ev::SubmitEvent| {
        ev.prevent_default();
        let candidates = candidates.get_untracked();
        let goal_name = goal_name.get_untracked();
        let mut proposal = RunProposal {
            cell: target.get_untracked(),
            model: model.get_untracked(),
            actions: actions.get_untracked(),
            cem: CemSettings {
                candidates,
                elites: (candidates / 8).max(2),
                iterations: iterations.get_untracked(),
                proposals: proposals.get_untracked(),
                ..CemSettings::default()
            },
            seed: 1,
            goal: None,
            remainder: Remainder::default(),
            region: RegionChoice::default(),
            target: GoalTarget::default(),
            goal_name: (!goal_name.is_empty()).then(|| goal_name.clone()),
        };
        error.set(None);
        leptos::task::spawn_local(async move {
            if !goal_name.is_empty() {
                match crate::api::get::<Grid>(&format!("/api/goals/{goal_name}")).await {
                    Ok(grid) => proposal.goal = Some(GoalRequest::Grid(grid)),
                    Err(failure) => {
                        error.set(Some(failure.message()));
                        return;
                    }
                }
            }
            if let Err(failure) = crate::api::call::<RunInfo>("POST", "/api/runs", &proposal).await
            {
                error.set(Some(failure.message()));
            }
            on_done();
        });
    };
    view! {
        <form class="panel propose" on:submit=submit aria-label="propose a run">
            <Show when=move || cell.is_none()>
                <label>
                    "Cell"
                    <select id="run-cell" on:change=move |ev| target.set(event_target_value(&ev).parse().unwrap_or(1))>
                        {move || link.cells.get().into_iter().map(|n| view! { <option value=n>{n}</option> }).collect_view()}
                    </select>
                </label>
            </Show>
            <label>
                "Goal"
                <select id="run-goal" on:change=move |ev| goal_name.set(event_target_value(&ev))>
                    <option value="">"the cell's goal"</option>
                    {move || saved.get().into_iter().map(|g| view! { <option value=g.name.clone()>{g.name.clone()}</option> }).collect_view()}
                </select>
            </label>
            <label>
                "Model"
                <select id="run-model" on:change=move |ev| model.set(event_target_value(&ev))>
                    {move || {
                        models
                            .get()
                            .map(|m| m.loaded)
                            .unwrap_or_else(|| vec!["heuristic".to_owned()])
                            .into_iter()
                            .map(|name| view! { <option value=name.clone() selected=name == "heuristic">{name.clone()}</option> })
                            .collect_view()
                    }}
                </select>
            </label>
            <NumberField id="run-actions" label="Actions" min=1 max=10000 value=actions />
            <NumberField id="run-candidates" label="CEM candidates" min=8 max=4096 value=candidates />
            <NumberField id="run-iterations" label="CEM iterations" min=1 max=10 value=iterations />
            <ProposalsSelect id="run-proposals" value=proposals />
            <button type="submit" class="primary" id="propose-run">"Propose run"</button>
        </form>
    }
}
