//! `scoopnet users`: operator accounts in the users file.

use anyhow::Context;

#[derive(Debug, clap::Subcommand)]
pub enum UsersCommand {
    /// Add an account; the password is read from the first line of stdin.
    Add {
        name: String,
        #[arg(long, value_enum)]
        role: scoopnet_web::users::Role,
        /// Change an existing account's password and role.
        #[arg(long)]
        replace: bool,
    },
    /// List the accounts and their roles.
    List,
}

pub fn run(file: &std::path::Path, command: UsersCommand) -> anyhow::Result<()> {
    use scoopnet_web::users::Users;
    match command {
        UsersCommand::Add {
            name,
            role,
            replace,
        } => {
            let mut line = String::new();
            std::io::stdin()
                .read_line(&mut line)
                .context("reading the password from stdin")?;
            let password = line.trim_end_matches(['\r', '\n']);
            let mut users = Users::load(file)?.unwrap_or_default();
            users.add(&name, role, password, replace)?;
            users.save(file)?;
            tracing::info!(user = name, ?role, file = %file.display(), "account saved");
        }
        UsersCommand::List => {
            let users = Users::load(file)?
                .with_context(|| format!("no users file at {}", file.display()))?;
            for user in &users.users {
                println!("{}\t{:?}", user.name, user.role);
            }
        }
    }
    Ok(())
}
